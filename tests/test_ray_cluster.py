"""scripts/reproduce.py on a Ray cluster whose nodes share no folder, and the parts of
scripts/cluster_runs.py that need no cluster.

The cluster test starts a head and a second node on this machine, as docs/reproduce.md says
(`ray start` with a token in RAY_AUTH_TOKEN_PATH, each node its own --temp-dir, the second with
its own REPRODUCE_NODE_ROOT and the custom resource {"node2": 1}), pins one tiny run to the second
node with --ray-resources, and checks that the run's small files come back into the driver's
out-root (its checkpoint stays on the node) and that the driver's report holds the run. Then it
deletes the driver's copy and runs the same command again: the node returns the finished run
without training it again. Both nodes are stopped in a finally, each by SIGTERM to its own
`ray start --block` (never `ray stop`, which stops every Ray process of the machine).
"""

import importlib.util
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import cluster_runs as cr  # noqa: E402


# ---- the parts without a cluster ---------------------------------------------------------------
def test_localize_moves_the_drivers_out_root_to_the_nodes():
    argv = ["py", "t.py", "--run-dir", "runs/r/a/seed0", "--demo-path", "/abs/r/demos/x.npz",
            "--other", "runs/rx", "runs/r"]
    assert cr.localize(argv, ["runs/r", "/abs/r"], "/node") == [
        "py", "t.py", "--run-dir", "/node/a/seed0", "--demo-path", "/node/demos/x.npz",
        "--other", "runs/rx", "/node"]


def test_path_arg_is_relative_inside_the_working_folder(tmp_path):
    assert cr.path_arg(tmp_path / "runs" / "x", tmp_path) == "runs/x"
    assert cr.path_arg(Path("/elsewhere/x"), tmp_path) == "/elsewhere/x"


def test_node_root_from_the_environment(monkeypatch):
    monkeypatch.delenv(cr.NODE_ROOT_ENV, raising=False)
    assert cr.node_root("/driver/out") == Path("/driver/out")
    monkeypatch.setenv(cr.NODE_ROOT_ENV, "/data/runs")
    assert cr.node_root("/driver/out") == Path("/data/runs")
    # a Ray task's working folder is a temporary copy of the code: relative means from home
    monkeypatch.setenv(cr.NODE_ROOT_ENV, "runs")
    assert cr.node_root("/driver/out") == Path.home() / "runs"


def test_small_files_leave_checkpoints_and_big_files_on_the_node(tmp_path, monkeypatch):
    for name, data in (("eval.csv", b"step\n"), ("checkpoint.pt", b"w"),
                       ("checkpoint.prev.pt", b"w"), ("checkpoint.pt.sha256", b"d"),
                       ("run.lock", b""), ("tb/events", b"e"), ("big.bin", b"x" * 11)):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_bytes(data)
    monkeypatch.setattr(cr, "MAX_FILE_BYTES", 10)
    files, kept = cr.small_files(tmp_path)
    assert files == {"eval.csv": b"step\n", "tb/events": b"e"}
    assert kept == ["big.bin", "checkpoint.prev.pt", "checkpoint.pt", "checkpoint.pt.sha256",
                    "run.lock"]
    assert cr.small_files(tmp_path / "absent") == ({}, [])


def test_store_files_skips_identical_files_and_refuses_paths_outside(tmp_path):
    d = tmp_path / "run"
    assert cr.store_files(d, {"eval.csv": b"a", "tb/e": b"b"}) == 2
    before = (d / "eval.csv").stat().st_mtime_ns
    time.sleep(0.01)
    assert cr.store_files(d, {"eval.csv": b"a", "tb/e": b"c"}) == 1
    assert (d / "eval.csv").stat().st_mtime_ns == before and (d / "tb/e").read_bytes() == b"c"
    with pytest.raises(ValueError, match="outside its run folder"):
        cr.store_files(d, {"/".join(("..", "escape")): b"x"})
    assert not (tmp_path / "escape").exists()


def test_merge_log_keeps_what_the_driver_has_from_another_node(tmp_path):
    log = tmp_path / "r.log"
    cr.merge_log(log, "$ train\nA1\n")
    cr.merge_log(log, "$ train\nA1\nA2\n")  # the same node's log, longer
    assert log.read_text() == "$ train\nA1\nA2\n"
    cr.merge_log(log, "$ train --resume\nB1\n")  # another node's
    cr.merge_log(log, "$ train --resume\nB1\nB2\n")
    assert log.read_text() == "$ train\nA1\nA2\n$ train --resume\nB1\nB2\n"
    cr.merge_log(log, "$ train --resume\nB1\nB2\n")  # nothing more
    assert log.read_text() == "$ train\nA1\nA2\n$ train --resume\nB1\nB2\n"


def test_placement_is_recorded_per_run(tmp_path):
    assert cr.read_placement(tmp_path) == {}
    cr.record_placement(tmp_path, "a/seed0", {"node_id": "n1", "host": "h"})
    cr.record_placement(tmp_path, "b/seed0", {"node_id": "n2", "host": "h"})
    cr.record_placement(tmp_path, "a/seed0", {"node_id": "n3", "host": "h"})
    assert {k: v["node_id"] for k, v in cr.read_placement(tmp_path).items()} == {
        "a/seed0": "n3", "b/seed0": "n2"}
    (tmp_path / cr.PLACEMENT).write_text("{broken")
    assert cr.read_placement(tmp_path) == {}


# ---- two nodes on this machine -----------------------------------------------------------------
HAS_RAY = importlib.util.find_spec("ray") is not None
RAY = str(Path(sys.executable).with_name("ray"))
TINY = ("--starting-step 100 --eval-every 150 --eval-episodes 1 --final-eval-episodes 1 "
        "--model-hidden 16 --ensemble-size 2 --num-elites 1 --critic-hidden 16 --policy-hidden 16 "
        "--disc-hidden 16")
RUN = "std0.5/InvertedPendulum-v4/n10/Ours/seed0"
START_S, SWEEP_S = 300, 900  # generous: on a loaded 2-core machine Ray takes minutes to start


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_node(args: list[str], folder: Path, env: dict) -> subprocess.Popen:
    """`ray start ... --block` in its own session, so that it and its children are ours to stop."""
    folder.mkdir(parents=True, exist_ok=True)
    out = open(folder / "ray_start.out", "w")
    return subprocess.Popen([RAY, "start", *args, "--disable-usage-stats", "--block",
                             "--dashboard-agent-listen-port", str(free_port())], cwd=folder,
                            env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def wait_for(proc: subprocess.Popen, out: Path, pattern: str, timeout: float) -> re.Match:
    t0 = time.time()
    while time.time() - t0 < timeout:
        m = re.search(pattern, out.read_text(errors="replace"))
        if m:
            return m
        if proc.poll() is not None:
            pytest.fail(f"ray start exited {proc.returncode}:\n{out.read_text()[-3000:]}")
        time.sleep(1)
    pytest.fail(f"ray start: no {pattern!r} after {timeout} s:\n{out.read_text()[-3000:]}")


def stop_node(proc: subprocess.Popen) -> None:
    """SIGTERM to our own `ray start --block`: it drains and stops its node's processes."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the session start_node made for it
            proc.wait(timeout=30)


def ours_left(tmp: Path) -> list[str]:
    """Processes whose command line names our temporary folder (the nodes' raylets, GCS, ...)."""
    left = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            text = cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(tmp) in text:
            left.append(text[:200])
    return left


def sweep(driver: Path, address: str, env: dict) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--table", "stochastic_main",
           "--envs", "InvertedPendulum-v4", "--methods", "Ours", "--num-expert-trajs", "10",
           "--seeds", "0", "--budget-scale", "0.003", "--out-root", str(driver), "--address",
           address, "--ray-resources", '{"node2": 1}', "--run-args", TINY, "--progress-every",
           "10"]
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    try:
        out, _ = p.communicate(timeout=SWEEP_S)
    except subprocess.TimeoutExpired:
        p.terminate()  # the driver leaves the cluster; the nodes stop in the test's finally
        out, _ = p.communicate(timeout=60)
        pytest.fail(f"the sweep ran past {SWEEP_S} s:\n{out}")
    return subprocess.CompletedProcess(cmd, p.returncode, out)


@pytest.mark.skipif(not HAS_RAY, reason="ray is not importable: pip install -r requirements.txt")
def test_a_run_on_a_second_node_comes_back_to_the_driver_and_again_after_deleting_it():
    t0 = time.time()
    # short: Ray's socket paths under --temp-dir must stay within 107 characters
    tmp = Path(tempfile.mkdtemp(prefix="rc", dir="/tmp"))
    token = tmp / "token"
    token.write_text(os.urandom(32).hex())
    token.chmod(0o600)
    base = {k: v for k, v in os.environ.items() if k != cr.NODE_ROOT_ENV}
    env = {**base, "RAY_AUTH_TOKEN_PATH": str(token)}
    node_root, driver = tmp / "node2_runs", tmp / "driver"
    nodes = []
    try:
        nodes.append(start_node(["--head", "--num-cpus", "1", "--include-dashboard=false",
                                 "--port", "0", "--ray-client-server-port", str(free_port()),
                                 "--temp-dir", str(tmp / "head")], tmp / "head_work", env))
        address = wait_for(nodes[0], tmp / "head_work" / "ray_start.out",
                           r"ray start --address='([^']+)'", START_S).group(1)
        nodes.append(start_node(["--address", address, "--num-cpus", "1", "--resources",
                                 '{"node2": 1}', "--temp-dir", str(tmp / "node2")],
                                tmp / "node2_work", {**env, cr.NODE_ROOT_ENV: str(node_root)}))
        wait_for(nodes[1], tmp / "node2_work" / "ray_start.out", "Ray runtime started", START_S)
        started = time.time() - t0

        r = sweep(driver, address, env)
        assert r.returncode == 0, r.stdout
        assert re.search(rf"finished: {RUN} in \d+:\d\d:\d\d on ", r.stdout), r.stdout
        assert "100% of the estimated work, 1/1 runs ended, 0 failed" in r.stdout
        mine, theirs = driver / RUN, node_root / RUN
        # the node kept the checkpoint; the driver got the small files, byte for byte
        assert (theirs / "checkpoint.pt").is_file() and not (mine / "checkpoint.pt").exists()
        small = ("eval.csv", "final.json", "args.json", "run_info.json")
        assert all((mine / f).read_bytes() == (theirs / f).read_bytes() for f in small)
        assert json.loads((mine / "args.json").read_text())["run_dir"] == str(theirs)
        log = driver / "logs" / (RUN.replace("/", "__") + ".log")
        assert log.read_text().count("$ ") == 1 and "done: best" in log.read_text()
        placed = json.loads((driver / cr.PLACEMENT).read_text())[RUN]
        assert placed["node_root"] == str(node_root)

        rep = subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--table",
                              "stochastic_main", "--envs", "InvertedPendulum-v4", "--methods",
                              "Ours", "--num-expert-trajs", "10", "--seeds", "0", "--report",
                              "--out-root", str(driver)], capture_output=True, text=True,
                             timeout=300, cwd=ROOT)
        assert rep.returncode == 0, rep.stderr
        line = next(ln for ln in rep.stdout.splitlines() if "| ME-IRL (Ours) |" in ln)
        assert "| 10 | ME-IRL (Ours) | 0 | 300 (100000, 0.003x) |" in line

        first = time.time() - t0
        node_eval = (theirs / "eval.csv").stat().st_mtime_ns
        shutil.rmtree(mine)
        log.unlink()
        again = sweep(driver, address, env)
        assert again.returncode == 0, again.stdout
        assert f"returned: {RUN}, finished earlier on " in again.stdout
        assert "no training" in again.stdout
        assert all((mine / f).read_bytes() == (theirs / f).read_bytes() for f in small)
        # not trained again: the node's files untouched, one command in the log
        assert (theirs / "eval.csv").stat().st_mtime_ns == node_eval
        assert log.read_text().count("$ ") == 1
        print(f"\nnodes up after {started:.0f} s, first sweep and report done at {first:.0f} s, "
              f"the test at {time.time() - t0:.0f} s")
    finally:
        for proc in reversed(nodes):
            stop_node(proc)
        time.sleep(2)
        left = ours_left(tmp)
        shutil.rmtree(tmp, ignore_errors=True)
    assert left == [], left
