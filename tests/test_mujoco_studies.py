"""The MuJoCo studies' scripts (studies/mujoco/<study>/): hand values, refusals, and the committed
tables rebuilt from the committed logs beside them."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STUDIES = ROOT / "studies" / "mujoco"
for folder in ("components", "idp_falling", "step_breakdown"):
    sys.path.insert(0, str(STUDIES / folder))
sys.path.insert(0, str(ROOT / "scripts"))


def test_component_table_reads_the_committed_logs(capsys):
    import component_table

    assert component_table.main() == 0
    out = capsys.readouterr()
    assert "missing" not in out.err
    assert out.out.count("\n| Inverted") == len(component_table.RUNS)


def test_learned_reward_table_rebuilds_from_the_committed_networks(capsys, monkeypatch):
    """studies/mujoco/idp_falling/learned_reward.md is what the script makes of the committed
    nets.pt files."""
    import learned_reward_along_episodes as lr

    monkeypatch.chdir(ROOT)
    runs = ["results/mujoco/defaults_check/runs/idp_defaults_seed0",
            "studies/mujoco/idp_falling/runs/idp_mask_seed0",
            "studies/mujoco/idp_falling/runs/idp_mask_centred_seed0",
            "studies/mujoco/idp_falling/runs/idp_norollouts_seed0",
            "studies/mujoco/idp_falling/runs/idp_unitscale_seed0"]
    out = ""
    for run in runs:
        assert lr.main(lr.Cli(run_dir=Path(run))) == 0
        out += capsys.readouterr().out + "\n"
    assert out == (STUDIES / "idp_falling" / "learned_reward.md").read_text()


def test_learned_reward_script_refuses_a_folder_without_a_run(tmp_path, capsys):
    import learned_reward_along_episodes as lr

    assert lr.run_cli(lr.main, lr.Cli, [str(tmp_path)]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_synthetic_states_share_outside_the_real_box(tmp_path, capsys):
    """Hand values: the real box is [0, 1] x [0, 0]; of four synthetic states one leaves it in the
    first coordinate (beyond the 10% margin) and two in the constant second one."""
    import numpy as np
    import synthetic_states as ss
    from runfiles import atomic_save

    real = np.array([[0.0, 0.0], [1.0, 0.0]], np.float32)
    synth = np.array([[0.5, 0.0], [1.05, 0.0], [1.2, 0.0], [0.5, 0.01], [0.5, -0.01]],
                     np.float32)[1:]
    share, share_varying, per = ss.outside_share(real, synth, 0.1)
    assert share == 0.75 and share_varying == 0.25 and per.tolist() == [0.25, 0.5]
    run = tmp_path / "run"
    run.mkdir()
    atomic_save({"step": 7, "rb": {"size": 2, "obs": real, "next_obs": real},
                 "gen": {"size": 4, "obs": synth, "next_obs": synth}}, run / "checkpoint.pt")
    assert ss.main(ss.Cli(run_dirs=[run])) == 0
    row = capsys.readouterr().out.splitlines()[-1]
    assert "| 7 | 2 | 4 | 0.7500 | 0.2500 | 1 (0.500), 0 (0.250) |" in row
    assert ss.run_cli(ss.main, ss.Cli, [str(tmp_path / "missing")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_step_breakdown_operator_table_ranks_by_self_cpu_time():
    import torch

    import step_breakdown

    a = torch.randn(256, 256)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(20):
            a @ a
        torch.relu(torch.randn(4))
    rows = step_breakdown.operator_table(prof, 3)
    assert rows[:2] == ["| operator | self CPU share | self CPU ms | calls |",
                        "|---|---:|---:|---:|"]
    assert len(rows) == 5
    shares = [float(r.split("|")[2].strip().rstrip("%")) for r in rows[2:]]
    assert shares == sorted(shares, reverse=True) and 0 < shares[0] <= 100
    assert any("aten::mm" in r for r in rows[2:])


def test_step_breakdown_rejects_a_negative_profile_size(capsys):
    import step_breakdown

    assert step_breakdown.main(["--torch-profile", "-1"]) == 2
    assert capsys.readouterr().err.startswith("error: --torch-profile")
