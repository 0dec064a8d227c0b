"""Every notebook in notebooks/ is stored with its outputs (fast: every cell that draws has one,
the file stays small, and no stored output shows an absolute path, a warning or stderr, a check
tried on doctored copies too), and runs top to bottom without an error with what it computed
holding: after its last cell, one more cell (run in the notebook's kernel) prints its variables
as JSON, which the test checks against a second way of knowing (the NumPy twin, a fresh search
in this process, counts the protocol fixes). Slow: the kernels start JAX and notebook 03 trains."""

import json
import re
from pathlib import Path

import nbformat
import numpy as np
import pytest

from experiments.notebooks import MAX_BYTES, NOTEBOOKS, execute

NOTEBOOK_PATHS = sorted(NOTEBOOKS.glob("*.ipynb"))
DRAWS = re.compile(r"plt\.show\(\)|display\(|plot_scores\(")  # a cell that shows a picture or table
SHOWN = ("image/png", "image/gif", "text/markdown")
MARK = "NOTEBOOK-VALUES "

# the cell appended to each notebook: it prints what the checks below read
PROBES = {
    "01_simulator.ipynb": """
print(MARK + json.dumps({
    "obs_shape": list(obs.shape), "n_vehicles": cfg.n_vehicles,
    "arrivals": int(infos.arrived.sum()), "crashes": int(infos.crashed.sum()),
    "start_pose": np.asarray(episode_start.pose).tolist(),
    "start_target": np.asarray(episode_start.target).tolist(),
    "throughput": results["throughput"],
    "door_pose": np.asarray(door_state.pose).tolist(),
    "door_target": np.asarray(door_state.target).tolist(),
    "door_ranges": door_ranges.tolist()}))
""",
    "02_local_puzzle.ipynb": """
print(MARK + json.dumps({
    "dep": list(map(int, local.dep)), "t": int(local.t), "t_start": int(local.t_start),
    "pose": np.asarray(local.pose).tolist(), "target": np.asarray(local.target).tolist(),
    "success": bool(plan.success), "lf_steps": int(plan.lf_steps),
    "actions": np.asarray(plan.actions).tolist(),
    "crashed": np.flatnonzero(crashed).tolist(), "arrived": np.flatnonzero(arrived).tolist()}))
""",
    "03_training.ipynb": """
print(MARK + json.dumps({
    "runs": {m: {k: r[k] for k in ("hf_samples", "lf_samples", "puzzles_found",
                                   "puzzles_solved", "scores", "final_score")}
             for m, r in runs.items()},
    "buffer_size": {m: np.asarray(c.buffer.size).tolist() for m, c in carries.items()},
    "protocol": [train_cfg.cycles, train_cfg.steps_per_cycle, train_cfg.num_envs,
                 train_cfg.eval_every, sim_cfg.n_vehicles],
    "dep": list(map(int, local.dep)), "success": bool(plan.success),
    "crashed": np.flatnonzero(crashed).tolist(), "arrived": np.flatnonzero(arrived).tolist()}))
""",
}


def run_notebook(path: Path, monkeypatch) -> dict:
    monkeypatch.setenv("MPLBACKEND", "Agg")  # the kernel inherits it: no display needed
    notebook = nbformat.read(path, as_version=4)
    probe = f"import json as json\nimport numpy as np\nMARK = {MARK!r}\n" + PROBES[path.name]
    notebook.cells.append(nbformat.v4.new_code_cell(probe))
    execute(notebook, path.parent)
    text = "".join(out.get("text", "") for out in notebook.cells[-1].outputs
                   if out.output_type == "stream")
    line = next(line for line in text.splitlines() if line.startswith(MARK))
    return json.loads(line[len(MARK):])


def test_every_notebook_has_a_probe():
    assert {p.name for p in NOTEBOOK_PATHS} == set(PROBES)


@pytest.mark.parametrize("path", NOTEBOOK_PATHS, ids=lambda p: p.stem)
def test_drawing_cells_have_stored_outputs(path):
    """`python -m experiments.notebooks` stored what every drawing cell shows, and no error."""
    assert path.stat().st_size <= MAX_BYTES
    cells = [c for c in nbformat.read(path, as_version=4).cells if c.cell_type == "code"]
    assert not [o for c in cells for o in c.outputs if o.output_type == "error"]
    drawing = [c for c in cells if DRAWS.search(c.source)]
    assert drawing
    for cell in drawing:
        shown = {k for o in cell.outputs for k in o.get("data", {})}
        assert shown & set(SHOWN), f"{path.name}: no stored output for\n{cell.source[:200]}"


ABSOLUTE_PATH = re.compile(r"/work/|/home/|/tmp/|/Users/|/root/|[A-Za-z]:\\")
WARNING = re.compile(r"Warning|WARNING")


def output_problems(notebook: nbformat.NotebookNode) -> list[str]:
    """What a stored output must not show: an absolute path of the machine that ran it, a
    warning, anything on stderr. Text outputs only (streams, text/*, tracebacks): base64
    images can hold '/tmp/' by chance."""
    problems = []
    for index, cell in enumerate(notebook.cells):
        for out in cell.get("outputs", []):
            where = f"cell {index} ({out.output_type})"
            if out.output_type == "stream" and out.name == "stderr":
                problems.append(f"{where}: stderr: {out.text[:120]!r}")
            texts = [out.get("text", ""), *out.get("traceback", [])]
            texts += [v if isinstance(v, str) else "".join(v)
                      for k, v in out.get("data", {}).items() if k.startswith("text/")]
            for text in texts:
                for pattern, what in ((ABSOLUTE_PATH, "an absolute path"), (WARNING, "a warning")):
                    found = pattern.search(text)
                    if found:
                        shown = text[max(0, found.start() - 40):found.end() + 40]
                        problems.append(f"{where}: {what}: {shown!r}")
    return problems


@pytest.mark.parametrize("path", NOTEBOOK_PATHS, ids=lambda p: p.stem)
def test_stored_outputs_hold_no_path_and_no_warning(path):
    assert output_problems(nbformat.read(path, as_version=4)) == []


DOCTORED = {  # one output each that the check above must refuse
    "stderr": nbformat.v4.new_output("stream", name="stderr", text="compiling...\n"),
    "a tmp path": nbformat.v4.new_output(
        "execute_result", data={"text/plain": "PosixPath('/tmp/tmps5zxf9fz/trained.gif')"},
        execution_count=1),
    "a home path": nbformat.v4.new_output("stream", name="stdout",
                                          text="results in /home/me/outputs\n"),
    "a windows path": nbformat.v4.new_output(
        "display_data", data={"text/html": "<p>C:\\Users\\me\\run</p>"}),
    "a warning": nbformat.v4.new_output(
        "stream", name="stdout", text="UserWarning: the figure layout has changed\n"),
    "a traceback": nbformat.v4.new_output(
        "error", ename="ValueError", evalue="x",
        traceback=['File "/work/mfsjax/sim/step.py", line 3']),
}


@pytest.mark.parametrize("kind", DOCTORED)
def test_the_output_check_refuses_a_doctored_notebook(kind, tmp_path):
    """A copy of a stored notebook with one bad output added fails the check; the copy
    without it passes."""
    notebook = nbformat.read(NOTEBOOK_PATHS[-1], as_version=4)
    code = next(cell for cell in notebook.cells if cell.cell_type == "code")
    code.outputs.append(DOCTORED[kind])
    copy = tmp_path / "doctored.ipynb"
    nbformat.write(notebook, copy)
    problems = output_problems(nbformat.read(copy, as_version=4))
    assert len(problems) == 1, problems
    code.outputs.pop()
    assert output_problems(notebook) == []


@pytest.mark.slow
def test_notebook_01_simulator(monkeypatch):
    from mfsjax import sim
    v = run_notebook(NOTEBOOK_PATHS[0], monkeypatch)
    cfg = sim.SimConfig()
    assert v["obs_shape"] == [cfg.n_vehicles, 2 + cfg.obs_laser_dim] == [6, 130]
    # the naive episode again, in the NumPy twin from the notebook's start state
    state = sim.np_make_state(np.asarray(v["start_pose"]), np.asarray(v["start_target"]))
    arrivals = crashes = 0
    for _ in range(40):
        state, info = sim.np_step(state, sim.np_naive_policy(state, cfg), cfg)
        arrivals, crashes = arrivals + int(info.arrived.sum()), crashes + int(info.crashed.sum())
    assert (v["arrivals"], v["crashes"]) == (arrivals, crashes)
    assert crashes == 2 and arrivals > 0  # "some vehicles park, two crash"
    assert {row["n_laser"] for row in v["throughput"]} >= {0, 128}
    # the bottleneck's lidar again, in the NumPy twin with the scene's walls
    from mfsjax.sim.obstacles import with_obstacles
    door_cfg = sim.SimConfig(scene="bottleneck", n_laser=32)
    layout = sim.layouts.layout(door_cfg)
    door = with_obstacles(sim.np_make_state(np.asarray(v["door_pose"]), np.asarray(
        v["door_target"])), layout.segments[0][layout.segment_mask[0]])
    np.testing.assert_allclose(v["door_ranges"], sim.np_lidar(door, door_cfg), atol=1e-4)


@pytest.mark.slow
def test_notebook_02_local_puzzle(monkeypatch):
    from mfsjax import puzzle, sim
    v = run_notebook(NOTEBOOK_PATHS[1], monkeypatch)
    assert len(v["dep"]) >= 2 and v["t"] - v["t_start"] == puzzle.T_H
    # the same search in this process finds the same plan
    lf = sim.SimConfig(n_vehicles=4).hf().lf().replace(n_vehicles=len(v["dep"]))
    plan = puzzle.solve(np.asarray(v["pose"]), np.asarray(v["target"]), lf, t_multi=2,
                        t_max=100)
    assert v["success"] and plan.success and plan.lf_steps == v["lf_steps"] <= 100
    np.testing.assert_allclose(plan.actions, v["actions"], atol=1e-6)
    # replayed in HF: no dep vehicle crashed and every one arrived
    assert not set(v["crashed"]) & set(v["dep"]) and set(v["dep"]) <= set(v["arrived"])


@pytest.mark.slow
def test_notebook_03_training(monkeypatch):
    v = run_notebook(NOTEBOOK_PATHS[2], monkeypatch)
    cycles, steps, envs, eval_every, n = v["protocol"]
    epochs = cycles // eval_every
    stored = [steps * envs * eval_every * (e + 1) for e in range(epochs)]
    sac, mfs = v["runs"]["sac"], v["runs"]["mfs"]
    assert sac["hf_samples"] == stored and sac["lf_samples"] == [0] * epochs
    assert all(h >= s for h, s in zip(mfs["hf_samples"], stored))  # rewinds re-simulate
    assert mfs["hf_samples"][-1] > stored[-1] and mfs["lf_samples"][-1] > 0
    assert 0 < mfs["puzzles_solved"][-1] <= mfs["puzzles_found"][-1]
    # every cycle stores exactly its episodes, for both methods
    assert v["buffer_size"] == {"sac": [stored[-1] * n], "mfs": [stored[-1] * n]}
    assert np.asarray(sac["scores"]).shape == (epochs, 1)
    # the head-on puzzle replayed under the mixed policy: the dep vehicles arrive unharmed
    assert v["success"] and not set(v["crashed"]) & set(v["dep"])
    assert set(v["dep"]) <= set(v["arrived"])
