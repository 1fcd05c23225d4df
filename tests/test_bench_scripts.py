"""The benchmark and table scripts: smoke runs at tiny budgets, and the committed tables rebuilt
from their committed logs (the figures themselves come from real runs, not tests)."""

import csv
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import bench_speed  # noqa: E402


def test_bench_speed_tiny_run_writes_both_ratios_and_times_the_baseline_commit(tmp_path):
    names = (bench_speed.EXPERT_SAC, bench_speed.SMALL_SAC, "ME-IRL (paper settings)",
             bench_speed.BASELINE, bench_speed.EXPERT_BASELINE)
    rc = bench_speed.main(bench_speed.Bench(env_id="InvertedPendulum-v4", steps=30, warmup_steps=10,
                                            starting_step=20, variants=names,
                                            baseline_commit="HEAD", out=str(tmp_path / "speed")))
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "speed.csv")))
    assert [r["variant"] for r in rows] == list(names)
    assert all(int(r["timed_steps"]) == 30 and int(r["warmup_steps"]) == 10 for r in rows)
    assert all(float(r["sps"]) > 0 and float(r["warmup_s"]) > 0 for r in rows)
    assert float(rows[0]["cost_vs_expert_sac"]) == 1.0 and float(
        rows[1]["cost_vs_small_sac"]) == 1.0
    assert float(rows[3]["speedup_vs_baseline"]) == 1.0 and float(
        rows[4]["speedup_vs_baseline"]) == 1.0
    text = (tmp_path / "speed.md").read_text()
    assert "vs --plain-sac SAC" in text and "at commit HEAD" in text and "cores)" in text
    assert bench_speed.md.make_env is bench_speed.MAKE_ENV  # the clock is taken off again


def test_bench_speed_clock_stamps_every_step_and_keeps_the_env_checkpointable():
    stamps = []
    env = bench_speed.clocked(bench_speed.MAKE_ENV, stamps)("InvertedPendulum-v4", 0.5)
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    assert len(stamps) == 5 and stamps == sorted(stamps)
    assert "mujoco" in bench_speed.md.env_state(env)


def test_bench_speed_rejects_unknown_variant(tmp_path, capsys):
    assert bench_speed.main(
        bench_speed.Bench(variants=("no such variant",), out=str(tmp_path / "x"))) == 2
    assert "unknown variants" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_bench_speed_keeps_an_existing_table_and_refuses_a_bad_seed(tmp_path, capsys):
    (tmp_path / "x.md").write_text("measured")
    assert bench_speed.main(bench_speed.Bench(out=str(tmp_path / "x"))) == 2
    assert "pass --force" in capsys.readouterr().err and (tmp_path
                                                          / "x.md").read_text() == "measured"
    assert bench_speed.main(bench_speed.Bench(seed=-1, out=str(tmp_path / "y"))) == 2
    assert "--seed must be in" in capsys.readouterr().err and not (tmp_path / "y.csv").exists()


def write_eval(path, returns):
    path.mkdir(parents=True)
    with open(path / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "return_mean", "reward_corr"])
        for i, r in enumerate(returns):
            w.writerow([1000 * (i + 1), r, 0.5])


def test_bench_learning_aggregates_across_roots_first_root_wins(tmp_path):
    import bench_learning

    a, b = tmp_path / "a", tmp_path / "b"
    write_eval(a / "InvertedPendulum-v4" / "ME-IRL-H1" / "seed0", [10, 30, 20])
    # shadowed by root a
    write_eval(b / "InvertedPendulum-v4" / "ME-IRL-H1" / "seed0", [999, 999, 999])
    write_eval(b / "InvertedPendulum-v4" / "DAC" / "seed0", [5, 1000, 1000])
    rc = bench_learning.main(
        bench_learning.Bench(envs=("InvertedPendulum-v4",), methods=("ME-IRL-H1", "DAC"),
                                                  seeds=(0,), total_timesteps=3000,
                             aggregate_only=True,
                                                  runs_root=str(a), extra_runs_roots=(str(b),),
                             out_dir=str(tmp_path / "o")))
    assert rc == 0
    rows = {r["method"]: r for r in csv.DictReader(open(tmp_path / "o" / "learning.csv"))}
    assert float(rows["ME-IRL-H1"]["best_return_mean"]) == 30 and float(
        rows["ME-IRL-H1"]["last_return_mean"]) == 20
    assert float(rows["DAC"]["best_return_mean"]) == 1000
    assert (tmp_path / "o" / "learning.png").is_file()


def test_learning_tables_rebuild_from_the_committed_logs(tmp_path):
    """Each committed MuJoCo learning table is what bench_learning.py makes of the logs beside
    it."""
    import bench_learning

    for study, kw in {
        "paper_budget": dict(envs=("InvertedPendulum-v4", "InvertedDoublePendulum-v4"),
                                           methods=("ME-IRL", "ME-IRL-H1", "DAC"),
                             total_timesteps=100_000),
                      "reduced_budget": dict(
                          methods=("ME-IRL", "ME-IRL-H1", "ME-IRL-GP10", "DAC", "DAC-GP10"),
                                             total_timesteps=20_000)}.items():
        out = tmp_path / study
        assert bench_learning.main(bench_learning.Bench(
            **kw, aggregate_only=True, out_dir=str(out),
            runs_root=f"results/mujoco/{study}/runs")) == 0
        assert (out / "learning.md").read_text() == (ROOT / "results" / "mujoco" / study
                                                     / "learning.md").read_text()


def test_atari_seed_table_rebuilds_from_the_committed_logs(tmp_path, capsys):
    import atari_results

    study = ROOT / "studies" / "atari" / "spaceinvaders_100k"
    entries = [f"{m}={study}/SpaceInvaders_{f}_small_100k_seed{s}_eval.csv"
               for m, f in (("ME-IRL", "meirl"), ("CNN-AIRL", "cnn-airl")) for s in (1, 2, 3)]
    atari_results.main(atari_results.Args(seed_table=entries, out_dir=str(tmp_path)))
    assert (tmp_path / "seed_table.csv").read_text() == (study / "seed_table.csv").read_text()
    assert (tmp_path / "seed_table.png").is_file()
    assert "| ME-IRL | 3 | 245.8 +- 25.6 |" in capsys.readouterr().out


def test_atari_entropy_target_table_rebuilds_from_the_committed_logs(tmp_path):
    import atari_results

    atari = ROOT / "studies" / "atari"
    study = atari / "spaceinvaders_100k_entropy"
    entries = []
    for name, flag in (("ME-IRL", "meirl"), ("CNN-AIRL", "cnn-airl")):
        # ME-IRL seed 1 at the default target is in the max-pool study, the rest in cnn16's
        for s in (1, 2, 3):
            folder = atari / ("spaceinvaders_100k_maxpool" if (flag, s) == ("meirl", 1)
                              else "spaceinvaders_100k_cnn16")
            entries.append(f"{name} target "
                           f"0.89={folder}/SpaceInvaders_{flag}_cnn16_small_100k_seed{s}_eval.csv")
        entries += [f"{name} target "
                    f"0.43={study}/SpaceInvaders_{flag}_cnn16_ent043_small_100k_seed{s}_eval.csv"
                    for s in (1, 2, 3)]
    atari_results.main(
        atari_results.Args(seed_table=entries, seed_table_name="seed_table_both_seeds123.csv",
                                          out_dir=str(tmp_path)))
    name = "seed_table_both_seeds123.csv"
    assert (tmp_path / name).read_text() == (study / name).read_text()


def test_atari_run_summary_rebuilds_the_policy_reward_baseline(tmp_path, capsys):
    import atari_results

    study = ROOT / "studies" / "atari" / "spaceinvaders_100k_entropy"
    entries = [
        f"{flag}-seed{s}={study}/SpaceInvaders_{flag}_cnn16_ent043_small_100k_seed{s}_eval.csv"
               for flag in ("meirl", "cnn-airl") for s in (1, 2, 3)]
    name = "run_summary_soft_logit.csv"
    atari_results.main(
        atari_results.Args(run_summary=entries, run_summary_name=name, best_at_games=5,
                                          out_dir=str(tmp_path)))
    committed = ROOT / "studies" / "atari" / "spaceinvaders_100k_policy_reward" / name
    assert (tmp_path / name).read_text() == committed.read_text()
    table = capsys.readouterr().out  # hand-checked against the eval.csv: ten evaluations, 10k-100k
    assert ("| meirl-seed1 | 226.1 | 275.0 (90k) | 242.5 | 320.6 | 482.5 (70k) | 362.0 | 1.16 | 10 "
            "| 318.0 |") in table
    assert ("| cnn-airl-seed3 | 253.3 | 278.0 (90k) | 254.5 | 221.7 | 385.0 (20k) | 359.0 | 0.60 | "
            "10 | 331.5 |") in table
    no_greedy = tmp_path / "x_eval.csv"
    no_greedy.write_text("global_step,return_mean\n10000,5\n")
    (tmp_path / "x_progress.csv").write_text("global_step,entropy\n10000,1.0\n")
    for bad in (f"a={no_greedy}", str(no_greedy), f"a={tmp_path / 'missing_eval.csv'}"):
        with pytest.raises(SystemExit) as e:
            atari_results.main(atari_results.Args(run_summary=[bad], out_dir=str(tmp_path / "bad")))
        assert e.value.code == 2 and capsys.readouterr().err.startswith("error: ")
    assert not (tmp_path / "bad").exists()
    # the --policy-reward f runs, as the README rebuilds them
    runs = sorted(committed.parent.glob("*_seed*_eval.csv"))
    entries = [f"{p.name[: -len('_eval.csv')].replace('_', '-', 1)}={p}" for p in runs]
    atari_results.main(atari_results.Args(run_summary=entries, run_summary_name="run_summary_f.csv",
                                          best_at_games=5, out_dir=str(tmp_path)))
    assert runs and (tmp_path / "run_summary_f.csv").read_text() == (
        committed.parent / "run_summary_f.csv").read_text()


def test_atari_per_method_default_tables_rebuild_and_match_the_readme(tmp_path):
    import atari_results

    atari = ROOT / "studies" / "atari"
    study = atari / "spaceinvaders_100k_per_method_default"
    cnn_airl_123 = (atari / "spaceinvaders_100k_entropy"
                    / "SpaceInvaders_cnn-airl_cnn16_ent043_small_100k")
    runs = []  # (method, seed, eval.csv), in the order of the folder's rebuild command
    for s in range(1, 9):
        if s <= 3:
            runs += [("ME-IRL", s,
                      atari / "spaceinvaders_100k_policy_reward" / f"meirl_seed{s}_eval.csv"),
                     ("CNN-AIRL", s, Path(f"{cnn_airl_123}_seed{s}_eval.csv"))]
        else:
            folder = atari / "spaceinvaders_100k_held_out_seeds" if s <= 6 else study
            runs += [("ME-IRL", s, folder / f"meirl_seed{s}_eval.csv"),
                     ("CNN-AIRL", s, folder / f"cnn-airl_seed{s}_eval.csv")]
    atari_results.main(
        atari_results.Args(run_summary=[f"{m}-seed{s}={p}" for m, s, p in runs], best_at_games=5,
                                          seed_table=[f"{m}={p}" for m, _, p in runs],
                           out_dir=str(tmp_path)))
    for name in ("run_summary.csv", "seed_table.csv"):
        assert (tmp_path / name).read_text() == (study / name).read_text(), name
    table = {r["method"]: r for r in csv.DictReader(open(study / "seed_table.csv"))}
    readme = (ROOT / "results" / "README.md").read_text()
    # results/README.md's Atari row of each method holds the table's figures
    for method, r in table.items():
        row = next(line for line in readme.splitlines() if line.startswith(f"| {method} (")
                   and "| 1-8 |" in line)
        for key in ("last", "greedy_last", "best_at_5_games"):
            assert f"{r[key + '_mean']} +- {r[key + '_std_over_runs']}" in row, (method, key)


def test_expert_table_has_the_paper_column_from_the_repository(capsys):
    import expert_table

    expert_table.main([])
    out = capsys.readouterr().out
    rows = [r for r in out.splitlines() if r.startswith("| ") and "-v4" in r]
    assert len(rows) == 10 and not [r for r in rows if "n/a" in r]
    atari = [r for r in out.splitlines() if r.startswith("| ALE/")]
    assert len(atari) == 2 and not [r for r in atari if "n/a" in r]
    assert expert_table.PAPER.is_relative_to(ROOT)


def test_readme_expert_table_is_the_scripts_output(tmp_path):
    import expert_table

    readme = (ROOT / "results" / "README.md").read_text()
    block = readme.split(expert_table.BEGIN)[1].split(expert_table.END)[0]
    # rebuild: python scripts/expert_table.py --write results/README.md
    assert block == "\n" + expert_table.tables()
    doc = tmp_path / "doc.md"
    doc.write_text(f"intro\n{expert_table.BEGIN}\nstale\n{expert_table.END}\nafter\n")
    expert_table.main(["--write", str(doc)])
    assert doc.read_text(
        ) == f"intro\n{expert_table.BEGIN}\n{expert_table.tables()}{expert_table.END}\nafter\n"
    doc.write_text("no markers\n")
    with pytest.raises(SystemExit) as e:  # a file without the markers is refused and left as it was
        expert_table.main(["--write", str(doc)])
    assert e.value.code == 2 and doc.read_text() == "no markers\n"


def test_expert_curves_join_the_parts_of_a_chain_and_rebuild_the_block_means(tmp_path, capsys):
    import expert_curves

    curves = expert_curves.curves()
    cheetah = curves[("HalfCheetah-v4", 0.0)]
    steps = [s for s, _ in cheetah]
    # part 1 and part 2 in one curve
    assert steps == sorted(set(steps)) and steps[0] == 5000 and 450000 in steps
    means = {(a, b): round(m) for a, b, _, m in expert_curves.block_means(cheetah, 50_000)}
    # the expert_training README
    assert means[(200_000, 250_000)] == 7682 and means[(400_000, 450_000)] == 8776
    walker = [s for s, _ in curves[("Walker2d-v4", 0.0)]]
    # the 450k copy replaces the 300k steps
    assert len(walker) == len(set(walker)) and walker[-1] == 450000
    assert expert_curves.block_means([(5, 1.0), (10, 3.0), (11, 5.0)], 10) == [(0, 10, 2, 2.0),
                                                                               (10, 20, 1, 5.0)]
    logs = tmp_path / "logs"
    (logs / "hopper_std0_part1").mkdir(parents=True)
    (logs / "hopper_std0_part1"
     / "progress.csv").write_text("step,kind,return_mean\n5,eval,1\n6,train,9\n")
    (logs / "hopper_std0_part2").mkdir()
    (logs / "hopper_std0_part2" / "progress.csv").write_text("step,kind,return_mean\n10,eval,3\n")
    (logs / "notes_std0_x").mkdir()
    (logs / "notes_std0_x" / "progress.csv").write_text("step,kind,return_mean\n1,eval,100\n")
    assert expert_curves.curves(logs) == {("Hopper-v4", 0.0): [(5, 1.0), (10, 3.0)]}
    out = tmp_path / "c.png"
    out.write_text("kept")
    # an existing figure is kept
    assert expert_curves.main(["--logs", str(logs), "--plot", str(out)]) == 2
    assert "pass --force" in capsys.readouterr().err and out.read_text() == "kept"
    assert expert_curves.main(["--logs", str(tmp_path / "none")]) == 2
    assert expert_curves.main(["--logs", str(logs), "--block", "0"]) == 2


def test_estimator_study_tables_rebuild_from_the_committed_logs(tmp_path):
    """Every committed table of the estimator studies (the Hopper, pendulum, HalfCheetah and
    Walker2d tables behind the README) is what mujoco_study.py makes of the committed eval logs."""
    import estimator_studies

    for study in estimator_studies.STUDIES:
        out = tmp_path / Path(study.out).name
        assert estimator_studies.rebuild(study, out) == 0, study.out
        assert out.with_suffix(".md").read_text() == (ROOT
                                                      / f"{study.out}.md").read_text(), study.out


def test_estimator_studies_refuse_an_unknown_study(capsys):
    import estimator_studies

    assert estimator_studies.main(estimator_studies.Cli(only=("results/mujoco/nowhere",))) == 2
    assert capsys.readouterr().err.count("\n") == 1


# Each committed report folder under results/reproduce/ is what `reproduce.py --report` makes of the
# runs its runs/ folder holds or links to; a cell's value pins that the comparison read real logs.
REPORTS = {
    # ME-IRL and DAC at the defaults, GAIL and AIRL through imitation, 10 stochastic demonstrations
    "stochastic_main_defaults": (
        ["--table", "stochastic_main", "--num-expert-trajs", "10", "--methods", "GAIL", "AIRL",
         "Ours", "DAC", "--envs", "InvertedPendulum-v4", "InvertedDoublePendulum-v4", "Hopper-v4",
         "HalfCheetah-v4", "Walker2d-v4"],
        ("stochastic_main.md",), ()),
    # the 100- and 1000-demonstration rows: InvertedDoublePendulum at 20k, Hopper's linked from the
    # policy ablation
    "stochastic_main_100_1000_demos": (
        ["--table", "stochastic_main", "--num-expert-trajs", "100", "1000", "--envs",
         "InvertedDoublePendulum-v4", "Hopper-v4", "--seeds", "0", "5", "10"],
        ("stochastic_main.md", "stochastic_main.csv"),
        ("| 164.9 [153.8, 176.1] |", "| 2179.5 [2033.9, 2455.6] |")),
    # ME-IRL and CNN-AIRL, --cnn-multiplier 16, seeds 1 2 3
    "atari_spaceinvaders_cnn16": (
        ["--table", "atari", "--envs", "SpaceInvaders", "--seeds", "1", "2", "3"],
        ("atari.md", "atari.csv"), ()),
    # ME-IRL and CNN-AIRL, seeds 1-3, against the life-loss PPO expert
    "atari_battlezone": (
        ["--table", "atari", "--envs", "BattleZone", "--seeds", "1", "2", "3"],
        ("atari.md", "atari.csv"),
        ("| 18266.7 [15200.0, 21400.0] |", "| 11866.7 [11600.0, 12400.0] |", "| 21100.0 |")),
    # the main table's expert beside the ablation, which has none
    "ablation_policy_100k": (
        ["--table", "ablation_policy", "--seeds", "0", "5", "10", "--budget-scale", "0.1"],
        ("ablation_policy.md",), ("| 1516.0 |",)),
    # the return and the model's held-out error per width
    "ablation_capacity_30k": (
        ["--table", "ablation_capacity", "--seeds", "0", "--budget-scale", "0.03"],
        ("ablation_capacity.md", "ablation_capacity.csv"),
        ("| 8 | 0 | 11.4818 [n=1] | 603.4 [n=1] |",)),
    # 1000 noise-free demonstrations at the stated fractions of the paper's budget
    "deterministic_main": (
        ["--table", "deterministic_main", "--envs", "InvertedPendulum-v4",
         "InvertedDoublePendulum-v4", "Hopper-v4", "Walker2d-v4", "--seeds", "0", "5", "10"],
        ("deterministic_main.md", "deterministic_main.csv"), ()),
}


@pytest.mark.parametrize("view", sorted(REPORTS))
def test_reproduce_report_rebuilds_from_the_committed_logs(view, tmp_path, capsys, monkeypatch):
    import reproduce

    flags, compared, cells = REPORTS[view]
    monkeypatch.chdir(ROOT)
    folder = f"results/reproduce/{view}"
    assert reproduce.main(
        [*flags, "--report", "--out-root", f"{folder}/runs", "--report-dir", str(tmp_path)]) == 0
    capsys.readouterr()
    for name in compared:
        assert (tmp_path / name).read_text() == (ROOT / folder / name).read_text(), name
    for cell in cells:
        assert cell in (tmp_path / compared[0]).read_text()
    assert list(tmp_path.glob("*.png")) and all(p.stat().st_size > 0
                                                for p in tmp_path.glob("*.png"))


def test_policy_gait_table_rebuilds_from_the_committed_actors(capsys, monkeypatch):
    """results/reproduce/deterministic_main/hopper_gait.md is what policy_gait.py makes of the
    committed actor.pt files (the final policies of the deterministic Hopper runs)."""
    import policy_gait

    monkeypatch.chdir(ROOT)
    d = "results/reproduce/deterministic_main/runs/std0/Hopper-v4/n1000"
    runs = [Path(f"{d}/{r}") for r in ("Ours/seed0", "Ours/seed5", "Ours/seed10", "DAC/seed0",
                                       "DAC/seed5", "DAC/seed10")]
    assert policy_gait.main(policy_gait.Cli(runs=tuple(runs))) == 0
    assert capsys.readouterr().out == (
        ROOT / "results/reproduce/deterministic_main/hopper_gait.md").read_text()


def test_policy_gait_refuses_a_folder_without_a_run_and_a_second_extract(tmp_path, capsys):
    import policy_gait

    assert policy_gait.run_cli(policy_gait.main, policy_gait.Cli, [str(tmp_path)]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    run = ROOT / "results/reproduce/deterministic_main/runs/std0/Hopper-v4/n1000/DAC/seed0"
    kept = tmp_path / "actor.pt"
    kept.write_bytes(b"kept")
    assert policy_gait.run_cli(policy_gait.main, policy_gait.Cli,
                               [str(run), "--extract", str(kept)]) == 2
    assert kept.read_bytes() == b"kept"


def test_best_at_games_cuts_each_evaluation_into_real_games_blocks(tmp_path, capsys):
    import atari_results

    games = [[100, 300, 0, 0], [200, 200, 100, 100]]  # two evaluations of four games
    assert atari_results.best_at_games(games, 4) == 150  # the plain best: means 100 and 150
    # blocks' bests 200 (either) and 100, averaged
    assert atari_results.best_at_games(games, 2) == 150
    assert atari_results.best_at_games(games, 1) == 175  # per game: 200, 300, 100, 100
    # one block: 133.3, 166.7
    assert atari_results.best_at_games(games, 3) == pytest.approx(500 / 3)
    with pytest.raises(SystemExit) as e:
        atari_results.best_at_games(games, 5)
    assert e.value.code == 2 and capsys.readouterr().err.startswith("error: ")
    with pytest.raises(SystemExit) as e:
        atari_results.main(atari_results.Args(best_at_games=-1, out_dir=str(tmp_path / "bad")))
    assert e.value.code == 2 and not (tmp_path / "bad").exists()
