"""Unit tests of skillbus.task.spec: the task files and their validation."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from skillbus.task.params import LearnerParams
from skillbus.task.spec import SCHEMA_VERSION, PrompSpec, Task, TaskError, load_task, parse_served_task, parse_task

TASKS = Path(__file__).resolve().parents[2] / "tasks"
TEXT_5_1 = (TASKS / "paper_5_1.toml").read_text()


def replace_once(text: str, old: str, new: str) -> str:
    """Replace the one occurrence of ``old``; fail loudly if the file changed shape."""
    assert text.count(old) == 1, f"expected exactly one {old!r} in the task file"
    return text.replace(old, new)


def drop_section(text: str, header: str) -> str:
    """Remove the table ``header`` (e.g. "[skill]") and its keys up to the next table."""
    lines = text.splitlines(keepends=True)
    start = [i for i, line in enumerate(lines) if line.strip() == header]
    assert len(start) == 1, f"expected exactly one {header} in the task file"
    i = start[0]
    j = i + 1
    while j < len(lines) and not lines[j].lstrip().startswith("["):
        j += 1
    return "".join(lines[:i] + lines[j:])


# ------------------------------------------------------------------ the task files
def test_both_task_files_load():
    for name in ("paper_5_1", "paper_5_2"):
        task = load_task(TASKS / f"{name}.toml")
        assert isinstance(task, Task)
        assert task.name == name
        assert task.skill.duration == 3.0
        assert task.sim.control_rate == 125.0
        assert task.promp.n_basis == 31


def test_paper_5_1_via_point_is_exact():
    task = load_task(TASKS / "paper_5_1.toml")
    assert len(task.via_points) == 1
    vp = task.via_points[0]
    assert vp.time == 1.5
    assert vp.q.tolist() == [0.8, -1.14, 1.2, -1.0, -0.18, -0.02]


def test_paper_5_2_via_points_are_exact():
    task = load_task(TASKS / "paper_5_2.toml")
    assert [v.time for v in task.via_points] == [1.0, 2.0]
    assert task.via_points[0].q.tolist() == [0.8, 1.9, 1.2, -1.0, -0.18, -0.22]
    assert task.via_points[1].q.tolist() == [0.55, -1.5, 1.34, -0.62, -0.7, 0.16]


def test_n_steps_and_time_grid_for_3_s_at_125_hz():
    task = parse_task(TEXT_5_1)
    assert task.n_steps == 376
    t = task.time_grid()
    assert t.shape == (376,)
    assert t[0] == 0.0
    np.testing.assert_allclose(t[-1], 3.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.diff(t), 1.0 / 125.0, rtol=0, atol=1e-15)


def test_digest_is_stable():
    a = parse_task(TEXT_5_1)
    b = load_task(TASKS / "paper_5_1.toml")
    assert re.fullmatch(r"[0-9a-f]{64}", a.digest())
    assert a.digest() == a.digest() == b.digest()
    # Comments and layout are not part of the task's identity.
    commented = "# a comment\n" + TEXT_5_1.replace("sigma = 0.05", "sigma   =   0.05   # noise")
    assert parse_task(commented).digest() == a.digest()


@pytest.mark.parametrize(
    "old, new",
    [
        ("sigma = 0.05", "sigma = 0.051"),
        ("n_rollouts = 10", "n_rollouts = 11"),
        ("time = 1.5", "time = 1.6"),
        ("q = [0.8, -1.14, 1.2, -1.0, -0.18, -0.02]", "q = [0.8, -1.14, 1.2, -1.0, -0.18, -0.03]"),
        ("std = 1e-4", "std = 2e-4"),
        ('name = "paper_5_1"', 'name = "paper_5_1b"'),
        ("demo_seed = 0", "demo_seed = 1"),
        ("via_point = 1e10", "via_point = 1e9"),
        ("physics_substeps = 4", "physics_substeps = 5"),
        ("n_basis = 31", "n_basis = 30"),
    ],
)
def test_digest_changes_when_a_field_changes(old, new):
    base = parse_task(TEXT_5_1).digest()
    assert parse_task(replace_once(TEXT_5_1, old, new)).digest() != base


def test_digests_of_the_two_paper_tasks_differ():
    assert load_task(TASKS / "paper_5_1.toml").digest() != load_task(TASKS / "paper_5_2.toml").digest()


def test_to_dict_has_the_file_layout():
    d = parse_task(TEXT_5_1).to_dict()
    assert d["schema"] == SCHEMA_VERSION
    assert set(d) == {"schema", "name", "description", "skill", "promp", "via_points", "cost", "sim", "learner"}
    assert d["via_points"] == [{"time": 1.5, "q": [0.8, -1.14, 1.2, -1.0, -0.18, -0.02], "std": 1e-4}]
    assert d["learner"]["sigma"] == 0.05


def test_defaults_fill_missing_optional_sections():
    text = drop_section(drop_section(TEXT_5_1, "[learner]"), "[promp]")
    task = parse_task(text)
    assert task.learner == LearnerParams() and task.promp == PrompSpec()
    assert task.digest() == parse_task(TEXT_5_1).digest()  # the paper's sections hold the defaults: the same task


def test_missing_file_raises_task_error_naming_the_path(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(TaskError, match="nope.toml"):
        load_task(path)


# --------------------------------------------------------------------- bad fields
VIA_Q = "q = [0.8, -1.14, 1.2, -1.0, -0.18, -0.02]"
SECOND_VIA = "\n[[via_points]]\ntime = {time}\nq = [0.1, -1.0, 1.0, -1.0, -0.2, 0.0]\n"
BAD_CASES = [
    # (id, edit of the text, text the message must contain)
    ("unknown-top-level", lambda s: replace_once(s, "schema = 1\n", "schema = 1\ncolour = 'red'\n"), "task.colour"),
    ("unknown-learner", lambda s: replace_once(s, "[learner]\n", "[learner]\nsigmaa = 0.1\n"), "learner.sigmaa"),
    ("unknown-via-point", lambda s: replace_once(s, "[[via_points]]\n", "[[via_points]]\nweight = 2\n"), "via_points[0].weight"),
    ("unknown-sim", lambda s: replace_once(s, "[sim]\n", "[sim]\ntimestep = 0.001\n"), "sim.timestep"),
    ("via-q-short", lambda s: replace_once(s, VIA_Q, "q = [0.8, -1.14, 1.2, -1.0, -0.18]"), "via_points[0].q"),
    ("via-q-long", lambda s: replace_once(s, VIA_Q, "q = [0.8, -1.14, 1.2, -1.0, -0.18, -0.02, 0.0]"), "via_points[0].q"),
    ("via-time-negative", lambda s: replace_once(s, "time = 1.5", "time = -0.5"), "via_points[0].time"),
    ("via-time-after-end", lambda s: replace_once(s, "time = 1.5", "time = 3.5"), "via_points[0].time"),
    ("via-std-negative", lambda s: replace_once(s, "std = 1e-4", "std = -1e-4"), "via_points[0].std"),
    ("sigma-negative", lambda s: replace_once(s, "sigma = 0.05", "sigma = -0.05"), "learner.sigma"),
    ("sigma-zero", lambda s: replace_once(s, "sigma = 0.05", "sigma = 0.0"), "learner.sigma"),
    ("n-rollouts-zero", lambda s: replace_once(s, "n_rollouts = 10", "n_rollouts = 0"), "learner.n_rollouts"),
    ("n-rollouts-float", lambda s: replace_once(s, "n_rollouts = 10", "n_rollouts = 10.0"), "learner.n_rollouts"),
    ("sigma-decay-above-1", lambda s: replace_once(s, "sigma_decay = 0.96", "sigma_decay = 1.5"), "learner.sigma_decay"),
    ("max-updates-zero", lambda s: replace_once(s, "max_updates = 100", "max_updates = 0"), "learner.max_updates"),
    ("missing-skill", lambda s: drop_section(s, "[skill]"), "missing section 'skill'"),
    ("missing-via-points", lambda s: drop_section(s, "[[via_points]]"), "missing section 'via_points'"),
    ("missing-goal", lambda s: replace_once(s, "goal = [1.2, -1.0, 0.9, -0.6, -0.3, 0.3]\n", ""), "skill.goal"),
    ("missing-duration", lambda s: replace_once(s, "duration = 3.0\n", ""), "skill.duration"),
    ("missing-via-time", lambda s: replace_once(s, "time = 1.5\n", ""), "via_points[0].time"),
    ("start-not-number", lambda s: replace_once(s, "start = [0.2, -1.8,", 'start = [0.2, "x",'), "skill.start[1]"),
    ("start-short", lambda s: replace_once(s, "start = [0.2, -1.8,", "start = ["), "skill.start"),
    ("goal-not-list", lambda s: replace_once(s, "goal = [1.2, -1.0, 0.9, -0.6, -0.3, 0.3]", "goal = 1.2"), "skill.goal"),
    ("invalid-toml", lambda s: replace_once(s, "sigma = 0.05", "sigma = "), "not valid TOML"),
    ("schema-2", lambda s: replace_once(s, "schema = 1\n", "schema = 2\n"), "schema is 2"),
    ("schema-string", lambda s: replace_once(s, "schema = 1\n", "schema = '1'\n"), "schema is '1'"),
    ("via-times-decreasing", lambda s: s + SECOND_VIA.format(time=1.0), "via_points times"),
    ("via-times-equal", lambda s: s + SECOND_VIA.format(time=1.5), "via_points times"),
    ("n-basis-1", lambda s: replace_once(s, "n_basis = 31", "n_basis = 1"), "promp.n_basis"),
    ("prior-std-negative", lambda s: replace_once(s, "prior_std = 0.01", "prior_std = -0.01"), "promp.prior_std"),
    ("bool-sigma", lambda s: replace_once(s, "sigma = 0.05", "sigma = true"), "learner.sigma"),
    ("bool-duration", lambda s: replace_once(s, "duration = 3.0", "duration = true"), "skill.duration"),
    ("bool-via-time", lambda s: replace_once(s, "time = 1.5", "time = false"), "via_points[0].time"),
    ("bool-n-basis", lambda s: replace_once(s, "n_basis = 31", "n_basis = true"), "promp.n_basis"),
    ("bool-in-start", lambda s: replace_once(s, "start = [0.2,", "start = [true,"), "skill.start[0]"),
    ("duration-zero", lambda s: replace_once(s, "duration = 3.0", "duration = 0.0"), "skill.duration"),
    ("n-demos-1", lambda s: replace_once(s, "n_demos = 10", "n_demos = 1"), "skill.n_demos"),
    ("cost-negative", lambda s: replace_once(s, "terminal = 1e3", "terminal = -1e3"), "cost weight 'terminal'"),
    ("position-gain-above-1", lambda s: replace_once(s, "position_gain = 0.5", "position_gain = 2.0"), "sim.position_gain"),
    ("name-empty", lambda s: replace_once(s, 'name = "paper_5_1"', 'name = ""'), "name is ''"),
]


@pytest.mark.parametrize("edit, field", [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES])
def test_bad_field_raises_task_error_naming_the_field(edit, field):
    text = edit(TEXT_5_1)
    assert text != TEXT_5_1
    with pytest.raises(TaskError) as info:
        parse_task(text, origin="bad.toml")
    msg = str(info.value)
    assert msg.startswith("bad.toml: ")
    assert field in msg, msg


def test_invalid_toml_message_gives_the_line():
    text = replace_once(TEXT_5_1, "sigma = 0.05", "sigma = ")
    line = text.splitlines().index("sigma = ") + 1
    with pytest.raises(TaskError, match=rf"not valid TOML.*line {line}"):
        parse_task(text)


def test_task_error_is_a_value_error():
    assert issubclass(TaskError, ValueError)


def test_a_served_task_is_parsed_only_under_its_own_digest():
    """What a worker and the learner's checker run: the served source, checked against the
    digest they were asked for (with the --profile it was served with)."""
    text = (TASKS / "paper_5_1.toml").read_text()
    cb3 = load_task(TASKS / "paper_5_1.toml", profile="ur5-cb3")
    served = parse_served_task(text, cb3.digest(), "ur5-cb3")
    assert served.digest() == cb3.digest() and served.sim == cb3.sim
    with pytest.raises(TaskError, match=f"task fetched for {cb3.digest()[:12]} has digest "
                                        f"{load_task(TASKS / 'paper_5_1.toml').digest()[:12]}"):
        parse_served_task(text, cb3.digest(), None)  # the same file, served without the profile
