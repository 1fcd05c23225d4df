"""The notebooks run top to bottom, are committed executed with their plots, and their committed
outputs are those of a fresh run.

Each notebook is executed once per pytest run (cached per module, failures included) with nbclient,
kernel `python3` (the venv's ipykernel), cwd = notebooks/, one BLAS thread. The time budget is
checked on the kernels' CPU time, which is what two idle cores would take, so a busy shared machine
does not make the test flaky; the per-cell timeout only guards against hangs. Stale outputs: the
text each code cell printed in the committed notebook must match the fresh execution, word for word,
with every number within 1%, except round-off: numbers below 1e-6 on both sides only need to stay
below it, and on a line that reports a claim holding (it says "holds"), numbers below 1e-2 on both
sides are round-off errors or their ratios to a round-off tolerance and only need to stay below
1e-2. Round-off is what CPUs with different vector units do not share: an Intel AVX-512 and an AMD
AVX2 machine print 7.8e-04 and
7.7e-04 of the same tolerance.
The planted-failure tests prove the runner reports a failing cell and the checks flag stale outputs
and missing conclusions.
"""

import re
import time
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
CELL_TIMEOUT_S = 900  # hang guard only: wall time on a loaded machine can be many times CPU time
TOTAL_CPU_BUDGET_S = 180  # the three notebooks together: under 3 minutes on two cores
ALGORITHM1_CPU_BUDGET_S = 60  # algorithm1.ipynb alone: under a minute on one core
# appended to the executed copy only: the kernel reports its own CPU time (all threads)
CPU_PROBE = ("import resource\n_ru = "
             "resource.getrusage(resource.RUSAGE_SELF)\nprint(f'KERNEL_CPU_S {_ru.ru_utime + "
             "_ru.ru_stime:.3f}')")
# minimum number of inline figures each notebook must draw
MIN_FIGURES = {"walkthrough.ipynb": 3, "theorems.ipynb": 4, "algorithm1.ipynb": 6}
# every result of the paper the theorems notebook checks must end in a printed, computed conclusion
THEOREMS = ("Theorem 1", "Proposition 1", "Theorem 2", "Theorem 3")
MAX_BYTES = 3_000_000  # executed, with figures: small enough to render when browsed
NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
REL_TOL, ROUND_OFF, ROUND_OFF_HOLDS = 1e-2, 1e-6, 1e-2

_executed: dict = {}


def execute(nb, cwd: Path = NB_DIR):
    """Run every cell of nb in a fresh python3 kernel with cwd; raises CellExecutionError on
    error."""
    NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                   resources={"metadata": {"path": str(cwd)}}).execute()
    return nb


def unexecuted_cells(nb) -> list:
    """Indices of code cells saved without an execution count (notebooks ship executed)."""
    return [i for i, c in enumerate(nb.cells) if c.cell_type == "code"
            and c.execution_count is None]


def cell_text(cell) -> str:
    """What a cell printed to stdout (stderr carries progress bars, such as the one of collecting
    demonstrations that a fresh clone has not cached yet)."""
    return "".join(o.get("text", "") for o in cell.outputs
                   if o.output_type == "stream" and o.get("name") == "stdout")


def same_numbers(a: str, b: str, round_off: float = ROUND_OFF) -> bool:
    x, y = float(a), float(b)
    if abs(x) < round_off and abs(y) < round_off:
        return True
    return abs(x - y) <= REL_TOL * max(abs(x), abs(y))


def differing_numbers(old: str, new: str) -> list:
    """(committed, fresh) number pairs that differ beyond the tolerances above, line by line."""
    bad = []
    for line_old, line_new in zip(old.splitlines(), new.splitlines()):
        round_off = ROUND_OFF_HOLDS if "holds" in line_old and "holds" in line_new else ROUND_OFF
        bad += [(a, b) for a, b in zip(NUMBER.findall(line_old), NUMBER.findall(line_new))
                if not same_numbers(a, b, round_off)]
    return bad


def stale_cells(committed, fresh) -> list:
    """'cell i: why' for each code cell whose committed printed text differs from the fresh
    run's."""
    stale = []
    pairs = [(i, c, f) for i, (c, f) in enumerate(zip(committed.cells, fresh.cells))
             if c.cell_type == "code"]
    for i, c, f in pairs:
        old, new = cell_text(c), cell_text(f)
        if NUMBER.sub("#", old) != NUMBER.sub("#", new):
            stale.append(f"cell {i}: printed text differs: {old[:80]!r} vs {new[:80]!r}")
        elif "cpu-dependent" in c.metadata.get("tags", []):
            continue  # hundreds of float32 training steps: their numbers differ between CPUs
        elif bad := differing_numbers(old, new):
            stale.append(f"cell {i}: numbers differ (committed, fresh): {bad[:5]}")
    return stale


def printed_text(nb) -> str:
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs
                   if o.output_type == "stream")


def missing_conclusions(nb) -> list:
    """The results in THEOREMS with no printed "CONCLUSION <result>:" line in nb's outputs."""
    text = printed_text(nb)
    return [r for r in THEOREMS if f"CONCLUSION {r}:" not in text]


def figure_count(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code"
               for o in c.outputs)


def kernel_cpu_seconds(nb) -> float:
    """The CPU time printed by CPU_PROBE in the last cell of an executed notebook."""
    found = re.findall(r"KERNEL_CPU_S ([0-9.]+)", printed_text(nb))
    if not found:
        raise ValueError("executed notebook has no KERNEL_CPU_S line: was CPU_PROBE appended?")
    return float(found[-1])


def executed(name: str):
    """(executed notebook, wall seconds, kernel CPU seconds), run once per pytest run; a failed
    run is cached too, so one broken notebook does not run again for every test."""
    if name not in _executed:
        nb = nbformat.read(NB_DIR / name, as_version=4)
        nb.cells.append(nbformat.v4.new_code_cell(CPU_PROBE))
        with pytest.MonkeyPatch.context() as mp:
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                mp.setenv(var, "1")  # the kernel inherits the environment: no BLAS thread fights
            t0 = time.perf_counter()
            try:
                execute(nb)
                _executed[name] = (nb, time.perf_counter() - t0, kernel_cpu_seconds(nb))
            except Exception as e:  # noqa: BLE001 - re-raised below, for every test that needs it
                _executed[name] = e
    if isinstance(_executed[name], Exception):
        raise _executed[name]
    return _executed[name]


@pytest.mark.parametrize("name", sorted(MIN_FIGURES))
def test_notebook_is_committed_executed_with_its_figures(name):
    nb = nbformat.read(NB_DIR / name, as_version=4)
    nbformat.validate(nb)
    assert unexecuted_cells(nb) == [], f"{name} has unexecuted cells: commit it executed"
    assert figure_count(nb) >= MIN_FIGURES[name]
    assert not [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
                if o.output_type == "error"]
    assert (NB_DIR / name).stat().st_size < MAX_BYTES


@pytest.mark.parametrize("name", sorted(MIN_FIGURES))
def test_committed_outputs_match_a_fresh_run(name):
    fresh, _, _ = executed(name)
    committed = nbformat.read(NB_DIR / name, as_version=4)
    assert stale_cells(committed, fresh) == [], f"{name}: re-execute it and commit the outputs"


@pytest.mark.parametrize("name", sorted(MIN_FIGURES))
def test_notebook_runs_top_to_bottom_with_figures(name):
    nb, _, _ = executed(name)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert errors == []
    assert figure_count(nb) >= MIN_FIGURES[name]


def test_theorems_notebook_prints_a_computed_conclusion_per_result():
    nb, _, _ = executed("theorems.ipynb")
    assert missing_conclusions(nb) == []
    # the conclusions are printed by code, not typed into markdown
    markdown = "".join(c.source for c in nb.cells if c.cell_type == "markdown")
    assert [r for r in THEOREMS if f"CONCLUSION {r}:" in markdown] == []


def test_walkthrough_shows_the_equilibrium_and_the_mujoco_section():
    nb, _, _ = executed("walkthrough.ipynb")
    text = printed_text(nb)
    assert "Theorem 1 holds here to solver precision" in text
    assert "log:" in text or "no MuJoCo CSV log found" in text


def test_algorithm1_shows_each_step_of_one_pass_and_the_later_passes():
    nb, _, cpu = executed("algorithm1.ipynb")
    text = printed_text(nb)
    for line in ("after 500 steps:", "pass 1 (t = 500)", "batch rows:", "pass 1, ", "cross-entropy",
                 "pass 1: SAC reward", "passes 2-400 done", "after 400 passes",
                 "deterministic policy"):
        assert line in text, f"algorithm1.ipynb no longer prints {line!r}"
    # the notebook calls the teaching file's steps, not copies of them
    source = "".join(c.source for c in nb.cells if c.cell_type == "code")
    for step in ("interact", "update_model", "synthetic_rollouts", "sample_batches",
                 "discriminator_inputs", "update_discriminator", "learned_reward", "update_sac"):
        assert f"mm.{step}(" in source and f"def {step}(" not in source
    assert cpu < ALGORITHM1_CPU_BUDGET_S, (f"algorithm1.ipynb used {cpu:.0f} s CPU, budget "
                                           f"{ALGORITHM1_CPU_BUDGET_S} s")


def test_notebooks_within_budget():
    runs = [executed(name) for name in sorted(MIN_FIGURES)]
    cpu, wall = sum(r[2] for r in runs), sum(r[1] for r in runs)
    assert cpu < TOTAL_CPU_BUDGET_S, (f"notebooks used {cpu:.0f} s CPU ({wall:.0f} s wall), budget "
                                      f"{TOTAL_CPU_BUDGET_S} s")


# ----------------------------------------------------------------------------- planted failures


def test_planted_failing_cell_is_reported(tmp_path):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("x = 1"),
                nbformat.v4.new_code_cell("assert x == 2, 'planted failure'")]
    with pytest.raises(CellExecutionError, match="planted failure"):
        execute(nb, cwd=tmp_path)


def test_planted_stale_outputs_are_flagged():
    def notebook(*texts):
        nb = nbformat.v4.new_notebook()
        nb.cells = [nbformat.v4.new_code_cell("print(...)") for _ in texts]
        for cell, text in zip(nb.cells, texts):
            cell.outputs = [nbformat.v4.new_output("stream", name="stdout", text=text)]
        return nb

    fresh = notebook("return fraction 0.986, error 2.1e-11\n", "best form transition_aware\n")
    assert stale_cells(notebook("return fraction 0.9861, error 3.5e-12\n",
                                "best form transition_aware\n"), fresh) == []
    assert [s[:6] for s in stale_cells(
        notebook("return fraction 0.950, error 2.1e-11\n", "best form state_action\n"),
                                       fresh)] == ["cell 0", "cell 1"]
    # on a line that says a claim holds, round-off ratios below 1e-2 may differ; elsewhere, or above
    # it, not
    held = notebook("thm1 claim 18 0.0007815 holds\n", "ratio 0.0007815\n",
                    "thm1 claim 18 0.45 holds\n")
    assert [s[:6] for s in stale_cells(
        held, notebook("thm1 claim 18 0.0007653 holds\n", "ratio 0.0007653\n",
                                                      "thm1 claim 18 0.40 holds\n"))] == ["cell 1",
                                                                                          "cell 2"]


def test_a_cpu_dependent_cell_is_held_to_its_text_not_its_numbers():
    """Planted contrast: a tagged cell may print other numbers, not other words; untagged, it may
    not print other numbers either."""
    def nb(text, tags):
        cell = nbformat.v4.new_code_cell("x", outputs=[nbformat.v4.new_output(
            "stream", name="stdout", text=text)], metadata={"tags": tags})
        return nbformat.v4.new_notebook(cells=[cell])

    assert stale_cells(nb("return 19.0\n", ["cpu-dependent"]), nb("return 23.0\n", [])) == []
    assert stale_cells(nb("return 19.0\n", ["cpu-dependent"]), nb("score 23.0\n", [])) != []
    assert stale_cells(nb("return 19.0\n", []), nb("return 23.0\n", [])) != []


def test_a_progress_bar_on_stderr_is_not_stale_output():
    """A fresh clone collects demonstrations with a progress bar on stderr that the committed run
    (cached demonstrations) did not print; stdout is what is compared, and it still is."""
    def nb(*outs):
        cell = nbformat.v4.new_code_cell("x", outputs=[nbformat.v4.new_output(
            "stream", name=n, text=t) for n, t in outs])
        return nbformat.v4.new_notebook(cells=[cell])

    committed = nb(("stdout", "return 19.0\n"))
    assert stale_cells(committed,
                       nb(("stderr", "collect 0/10\r"), ("stdout", "return 19.0\n"))) == []
    assert stale_cells(committed, nb(("stdout", "return 23.0\n"))) != []


def test_planted_unexecuted_cell_is_flagged():
    nb = nbformat.read(NB_DIR / "walkthrough.ipynb", as_version=4)
    code = [i for i, c in enumerate(nb.cells) if c.cell_type == "code"]
    nb.cells[code[1]].execution_count = None
    assert unexecuted_cells(nb) == [code[1]]


def test_planted_missing_cpu_probe_is_an_error():
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("print(1)")]
    nb.cells[0].outputs = [nbformat.v4.new_output("stream", name="stdout", text="1\n")]
    with pytest.raises(ValueError, match="KERNEL_CPU_S"):
        kernel_cpu_seconds(nb)


def test_planted_missing_conclusion_is_detected():
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("print(...)"),
                nbformat.v4.new_markdown_cell("CONCLUSION Theorem 2: typed")]
    nb.cells[0].outputs = [nbformat.v4.new_output("stream", name="stdout",
                                                  text="CONCLUSION Theorem 1: x\nTheorem 3\n")]
    assert missing_conclusions(nb) == ["Proposition 1", "Theorem 2", "Theorem 3"]
