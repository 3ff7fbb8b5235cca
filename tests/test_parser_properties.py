"""Property tests (hypothesis) on the parsers a user feeds: maze files, ``--set`` values, composition weights and
registry references. For any text: a result, or a CsqlError whose message is one line; never another exception."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from composable_sql.algos import prepare
from composable_sql.compose import parse_weights, resolve_weights
from composable_sql.config_docs import apply_overrides, validate_config
from composable_sql.ddpg import DDPGConfig
from composable_sql.errors import CsqlError
from composable_sql.registry import entry_name_for_task, is_ref, parse_ref, validate_name
from composable_sql.sql import SQLConfig
from composable_sql.tasks.maze import MazeEnv, parse_maze

SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _one_line(err: CsqlError) -> None:
    msg = str(err)
    assert msg and len(msg.splitlines()) == 1, f"not one line: {msg!r}"


def _never_a_traceback(fn, *args, one_line: bool = True):
    """fn(*args), or None after a CsqlError (one line unless ``one_line`` is False); any other exception fails."""
    try:
        return fn(*args)
    except CsqlError as e:
        if one_line:
            _one_line(e)
        return None


# --------------------------------------------------------------------------- maze files
MAZE_CHARS = st.sampled_from(list("#.SG")) | st.characters()
maze_rows = st.lists(st.text(MAZE_CHARS, min_size=0, max_size=8), min_size=0, max_size=7)
separator = st.sampled_from(["---", "----", "--- after 3", "--- after 0", "--- after 99999999999999999999",
                             "---after", "--- after -1", "--- after ³", "--- after ١٢"])


@st.composite
def grid_rows(draw) -> list[str]:
    """A rectangle of walls and free cells with one S and one G dropped in (they may land on each other), and
    trailing spaces sometimes: mostly mazes that parse, some with the goal walled off."""
    h, w = draw(st.integers(1, 6)), draw(st.integers(1, 8))
    cells = [[draw(st.sampled_from("#..")) for _ in range(w)] for _ in range(h)]
    for ch in "SG":
        cells[draw(st.integers(0, h - 1))][draw(st.integers(0, w - 1))] = ch
    return ["".join(row) + draw(st.sampled_from(["", " ", "\t"])) for row in cells]


@st.composite
def maze_texts(draw) -> str:
    """Near-mazes (a grid, or the characters a maze uses; a separator and a change layout sometimes), or any text."""
    kind = draw(st.integers(0, 2))
    if kind == 0:
        return draw(st.text())
    rows = draw(grid_rows() if kind == 1 else maze_rows)
    if draw(st.booleans()):
        rows = [*rows, draw(separator), *draw(grid_rows() | maze_rows)]
    newline = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    return newline.join(rows)


@SETTINGS
@given(maze_texts())
def test_any_maze_text_parses_or_is_a_one_line_error(text):
    maze = _never_a_traceback(parse_maze, text, "m.txt")
    if maze is not None:  # what parses builds an env, or says why not (an unreachable goal)
        env = _never_a_traceback(MazeEnv, maze)
        if env is not None:
            obs, _ = env.reset(seed=0)
            assert obs in env.observation_space


def test_a_valid_maze_round_trips_through_its_text():
    maze = parse_maze("#####\n#S.G#\n#####\n--- after 2\n#####\n#S#G#\n#####\n")
    assert maze.change_after == 2 and parse_maze(maze.layout.text()).layout.text() == maze.layout.text()


# --------------------------------------------------------------------------- --set key=value
SQL_FIELDS = [f.name for f in dataclasses.fields(SQLConfig)]
DDPG_FIELDS = [f.name for f in dataclasses.fields(DDPGConfig)]
LOOP_FIELDS = ["steps", "warmup_steps", "learning_starts", "updates_per_step", "eval_every", "eval_episodes",
               "checkpoint_every", "state_sample", "seed"]
VALUES = st.text() | st.sampled_from(["1", "0", "-1", "1e3", "nan", "inf", "-inf", "1.5", "true", "256,256", ",",
                                      "", " ", "1,x", "１２", "²", "0x10", "1_000", "9" * 400])


@st.composite
def set_items(draw, fields: list[str]) -> str:
    """``key=value`` with a real key (sometimes dashed, spaced or cased wrong), or any text."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.text())
    key = draw(st.sampled_from(fields))
    key = draw(st.sampled_from([key, key.replace("_", "-"), f" {key} ", key.upper(), key + "x"]))
    return f"{key}={draw(VALUES)}"



def _apply_and_validate(item: str, one_line: bool) -> None:
    cfg = _never_a_traceback(apply_overrides, SQLConfig(), None, [item], one_line=one_line)
    if cfg is not None:
        _never_a_traceback(validate_config, cfg, one_line=one_line)


@SETTINGS
@given(set_items(SQL_FIELDS))
def test_any_set_value_of_the_sql_config_is_applied_or_a_csql_error(item):
    _apply_and_validate(item, one_line=False)


@SETTINGS
@given(set_items(SQL_FIELDS))
def test_any_set_value_of_the_sql_config_is_applied_or_a_one_line_error(item):
    _apply_and_validate(item, one_line=True)


RUN_SETS = st.lists(set_items([*SQL_FIELDS, *DDPG_FIELDS, *LOOP_FIELDS]), min_size=1, max_size=3)


@SETTINGS
@given(st.sampled_from(["sql", "ddpg"]), RUN_SETS)
def test_any_set_of_a_training_run_is_prepared_or_a_csql_error(algo, items):
    """What ``csql train --set ...`` runs before anything else: learner and loop fields, validated."""
    _never_a_traceback(prepare, "multigoal", algo, 100, 0, None, items, {}, "cpu", one_line=False)


@SETTINGS
@given(st.sampled_from(["sql", "ddpg"]), RUN_SETS)
def test_any_set_of_a_training_run_is_prepared_or_a_one_line_error(algo, items):
    _never_a_traceback(prepare, "multigoal", algo, 100, 0, None, items, {}, "cpu")


def test_a_set_value_without_a_line_break_gives_a_one_line_error():
    for item in ["alpha=x", "hidden=1,x", "bogus=1", "batch_size=0", "gamma=1", "alpha=nan", "=1", "alpha"]:
        with pytest.raises(CsqlError) as err:
            prepare("multigoal", "sql", 100, 0, None, [item], {}, "cpu")
        _one_line(err.value)


# --------------------------------------------------------------------------- --weights
WEIGHT_TEXT = st.text() | st.lists(
    st.sampled_from(["1", "0", "0.5", "-1", "nan", "inf", "1e308", "1e309", "1e7", " 2 ", "", "x", "1_0", "٣"]),
    min_size=1, max_size=5).map(",".join)


@SETTINGS
@given(WEIGHT_TEXT, st.integers(1, 4))
def test_any_weights_text_is_parsed_and_resolved_or_a_one_line_error(text, n):
    weights = _never_a_traceback(parse_weights, text)
    if weights is not None or text == "":
        w = _never_a_traceback(resolve_weights, n, weights)
        if w is not None:
            assert len(w) == n and sum(w) > 0 and all(x >= 0 for x in w)


# --------------------------------------------------------------------------- registry references
REF_TEXT = st.text() | st.builds(
    lambda name, sep, ver: f"{name}{sep}{ver}",
    st.text(st.sampled_from(list("ab/_-.+@ 1")), max_size=10),
    st.sampled_from(["", "@", "@@"]),
    st.text(st.sampled_from(list("0123456789²①١x-+ latest")), max_size=6),
)


@SETTINGS
@given(REF_TEXT)
def test_any_registry_reference_parses_or_is_a_one_line_error(text):
    parsed = _never_a_traceback(parse_ref, text)
    assert is_ref(text) == (parsed is not None)
    if parsed is not None:
        name, version = parsed
        assert validate_name(name) == name and (version is None or version >= 1)
        assert parse_ref(name if version is None else f"{name}@{version}") == parsed  # the canonical form


@SETTINGS
@given(st.text())
def test_any_task_name_gives_a_valid_default_entry_name_or_a_one_line_error(task):
    name = _never_a_traceback(entry_name_for_task, task)
    if name is not None:
        assert validate_name(name) == name


@pytest.mark.parametrize("ref", ["a@²", "a@①", "a@١", "a@03", "a@0", "a@-1", "a@", "@1", "a@1@2"])
def test_references_with_odd_versions_are_one_line_errors(ref):
    with pytest.raises(CsqlError) as err:
        parse_ref(ref)
    _one_line(err.value)
