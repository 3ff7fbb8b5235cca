"""Property tests (hypothesis) on the parsers a user feeds: maze files, ``--set`` values, composition weights,
registry references and sweep grids (``--task`` / ``--algo`` lists, ``--seeds``, ``--grid``, a sweep's ``--set``).
For any text: a result, or a CsqlError whose message is one line (for sweep grids: naming the bad part); never
another exception."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from composable_sql.composition.qsum import parse_weights, resolve_weights
from composable_sql.config_fields import apply_overrides, validate_config
from composable_sql.errors import CsqlError
from composable_sql.learners.ddpg import DDPGConfig
from composable_sql.learners.sql import SQLConfig
from composable_sql.seeding import MAX_SEED
from composable_sql.storage.registry import entry_name_for_task, is_ref, parse_ref, validate_name
from composable_sql.sweep.grid import MAX_SWEEP_SEEDS, OWN_FIELDS, parse_grid, parse_list, parse_seeds, parse_sets
from composable_sql.tasks.maze import MazeEnv, parse_maze
from composable_sql.training.algos import prepare

SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEWER = settings(SETTINGS, max_examples=100)
"""For the constructive sweep-grid properties (each example is a valid grid whose result is known)."""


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


# --------------------------------------------------------------------------- sweep grids (csql sweep)
def _sweep_error(fn, *args) -> str | None:
    """fn(*args) -> None, or the message of its CsqlError, checked to be one line; any other exception fails."""
    try:
        fn(*args)
    except CsqlError as e:
        _one_line(e)
        return str(e)
    return None


LIST_TEXT = st.text() | st.lists(st.sampled_from(["a", "b", " a ", "", " ", "x\ny", "c\td", "é", "\x00"]),
                                 max_size=5).map(",".join)


@SETTINGS
@given(LIST_TEXT, st.sampled_from(["task", "algo"]))
def test_any_sweep_list_parses_or_is_a_one_line_error_naming_the_text(text, field):
    msg = _sweep_error(parse_list, text, field)
    if msg is not None:
        assert msg.startswith(f"{field} {text!r}: ")
    else:
        items = parse_list(text, field)
        assert items and len(set(items)) == len(items) and all(x and x == x.strip() and "," not in x for x in items)


TOKEN = st.text(st.characters(blacklist_characters=",", blacklist_categories=("Cs",)), min_size=1, max_size=6).filter(
    lambda s: s.strip() == s)
PAD = st.sampled_from(["", " ", "  ", "\t"])


@FEWER
@given(st.lists(TOKEN, min_size=1, max_size=5, unique=True), st.data())
def test_a_sweep_list_written_with_any_spacing_gives_its_items(items, data):
    text = ",".join(data.draw(PAD) + x + data.draw(PAD) for x in items)
    assert parse_list(text, "task") == items


SEED_ITEMS = st.sampled_from(["0", "1", "7", "0-3", "2-2", "5-2", "-1", "1-", "x", "", " 3 ", "1.5", "٣", "²", "007",
                              "0-4294967295", "4294967295", "4294967296", "0-" + "9" * 40, "9" * 5000, "1--2"])
SEED_TEXT = st.text() | st.lists(SEED_ITEMS, min_size=1, max_size=4).map(",".join)


@SETTINGS
@given(SEED_TEXT)
def test_any_seeds_text_parses_or_is_a_one_line_error_naming_the_text(text):
    msg = _sweep_error(parse_seeds, text)
    if msg is not None:
        assert msg.startswith(f"seeds {text!r}: ")
    else:
        seeds = parse_seeds(text)
        assert seeds and len(set(seeds)) == len(seeds) and all(0 <= s <= MAX_SEED for s in seeds)


@FEWER
@given(st.lists(st.tuples(st.integers(0, 50), st.integers(0, 4)), min_size=1, max_size=4), st.data())
def test_seed_ranges_give_every_seed_of_each_range_in_order(spans, data):
    """Ranges laid end to end with gaps, written as ``lo-hi`` or (one seed) ``lo``: the seeds, in order."""
    items, want, lo = [], [], 0
    for gap, length in spans:
        lo += gap
        hi = lo + length
        items.append(f"{lo}-{hi}" if length or data.draw(st.booleans()) else str(lo))
        want.extend(range(lo, hi + 1))
        lo = hi + 1
    assert parse_seeds(",".join(data.draw(PAD) + x for x in items)) == want


@pytest.mark.parametrize("text, bad", [
    ("0-3,x", "'x' is not a seed"), ("0-3,5-2", "the range 5-2 ends before it starts"),
    ("0-3,2", "seed 2 is given twice"), ("0,,1", "no empty items"), ("1,1", "'1' is given twice"),
    ("0-4294967296", "seeds must be between 0 and 4294967295"), ("0-" + "9" * 5000, "seeds must be between 0 and"),
    ("0-4294967295", "seeds in one sweep"), ("0-99999,100000-199999", "seeds in one sweep"),
])
def test_a_bad_seeds_text_is_a_quick_one_line_error_naming_the_bad_part(text, bad):
    """Also: a huge range is refused before it is expanded, and a long number before Python's int() refuses it."""
    import time

    t0 = time.perf_counter()
    msg = _sweep_error(parse_seeds, text)
    assert msg is not None and bad in msg, msg
    assert time.perf_counter() - t0 < 1.0


def test_seeds_with_many_leading_zeros_are_the_seeds():
    assert parse_seeds("0" * 5000 + "3-" + "0" * 30 + "5") == [3, 4, 5]


def test_the_most_seeds_a_sweep_takes_parse():
    seeds = parse_seeds(f"0-{MAX_SWEEP_SEEDS - 2},{MAX_SWEEP_SEEDS + 10}")
    assert len(seeds) == MAX_SWEEP_SEEDS and seeds[-1] == MAX_SWEEP_SEEDS + 10
    assert "seeds in one sweep" in _sweep_error(parse_seeds, f"0-{MAX_SWEEP_SEEDS}")


GRID_KEY = st.sampled_from(["alpha", "hidden", "gamma", "seed", "steps", "task", "qf-lr", " alpha ", "", "a\nb",
                            "a b", "ä", "1x", "x=y"]) | st.text(max_size=6)
GRID_VALUES = st.lists(st.sampled_from(["1", "0.5", "64,64", "", " ", "1;2", "x", "1\n2", "'"]), max_size=4)


@st.composite
def grid_items(draw, sep: str) -> str:
    """``key=v1<sep>v2...`` with a real, a flag's or an odd key, or any text."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.text())
    return f"{draw(GRID_KEY)}={sep.join(draw(GRID_VALUES))}"


def _names_an_item(msg: str, items: list[str]) -> bool:
    """The message names one of the items (as written, its repr, or its key)."""
    keys = [str(i).partition("=")[0].strip().replace("-", "_") for i in items]
    return any(repr(x) in msg or f" {x}:" in msg for x in [*items, *keys])


@SETTINGS
@given(st.lists(grid_items(",") | grid_items(";"), max_size=3))
def test_any_grid_parses_or_is_a_one_line_error_naming_the_bad_item(items):
    msg = _sweep_error(parse_grid, items, {"hidden"})
    if msg is not None:
        assert msg.startswith("grid ") and _names_an_item(msg, items), msg
    else:
        axes = parse_grid(items, {"hidden"})
        assert len(axes) == len(items) and len({k for k, _ in axes}) == len(axes)
        assert all(k.isidentifier() and k not in OWN_FIELDS and v and len(set(v)) == len(v) for k, v in axes)


FIELD = st.from_regex(r"[a-z][a-z0-9_]{0,8}", fullmatch=True).filter(lambda k: k not in OWN_FIELDS)
VALUE = TOKEN.filter(lambda v: not set(v) & set(",;"))


@FEWER
@given(st.lists(st.tuples(FIELD, st.booleans(), st.lists(VALUE, min_size=1, max_size=3, unique=True)),
                min_size=1, max_size=3, unique_by=lambda a: a[0]), st.data())
def test_a_grid_written_with_any_spacing_gives_its_axes(axes, data):
    """Axes of distinct keys and values, with spaces around each part: the same axes back. The values of a
    list-valued field (``hidden``) are ``;``-separated and may hold commas (``16,16;32,32``)."""
    lists = {k for k, is_list, _ in axes if is_list}
    want = [(k, [f"{v},{v}" for v in vals] if is_list else vals) for k, is_list, vals in axes]
    items = [data.draw(PAD) + k + data.draw(PAD) + "=" + (";" if k in lists else ",").join(
        data.draw(PAD) + v + data.draw(PAD) for v in vals) for k, vals in want]
    assert parse_grid(items, lists) == want


@SETTINGS
@given(st.lists(grid_items(","), max_size=3), st.sets(st.sampled_from(["alpha", "gamma", "a\nb"]), max_size=2))
def test_any_set_of_a_sweep_parses_or_is_a_one_line_error_naming_the_bad_item(items, grid_keys):
    msg = _sweep_error(parse_sets, items, grid_keys)
    if msg is not None:
        assert msg.startswith("set ") and _names_an_item(msg, items), msg
    else:
        assert parse_sets(items, grid_keys) == items


@pytest.mark.parametrize("fn, items, bad", [
    (parse_grid, ["a\nb=1", "a\nb=2"], r"'a\nb'"), (parse_grid, ["al pha=1"], "'al pha'"),
    (parse_sets, ["a\nb=1", "a\nb=2"], r"'a\nb'"), (parse_grid, ["seed=1,2"], "`seeds`"),
    (parse_grid, ["alpha=1", "alpha=2"], "this axis is given twice"), (parse_sets, ["alpha=1"], "`grid` axis"),
])
def test_a_bad_grid_or_set_key_is_a_one_line_error_naming_it(fn, items, bad):
    msg = _sweep_error(fn, items, {"alpha"} if fn is parse_sets else set())
    assert msg is not None and bad in msg, msg
