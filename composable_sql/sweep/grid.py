"""The grid of a sweep: tasks x algos x ``grid`` settings x seeds, one ``Trial`` per point.

No Ray here: parsing (``seeds`` ``0-9``, ``grid`` ``KEY=V1,V2``, ``;`` between values of list-valued fields such as
``hidden=64,64;128,128``), expansion in a fixed order, and the registry entry name of each trial
(``<task>-<setting-slug>-s<seed>``, never shared by two trials of a sweep). Checking the values against the
learners' configs is ``sweep.plan``'s job (through ``composable_sql.training.algos.prepare``).
"""

from __future__ import annotations

import hashlib
import itertools
import re
import typing
from dataclasses import asdict, dataclass, fields, replace

from composable_sql.config_fields import set_key
from composable_sql.errors import CsqlError

PEER_ALGOS = ("sb3-sac", "sb3-ddpg")
"""Stable-Baselines3 learners run beside ours (``sweep.peers``); they take no ``grid`` axes or learner fields."""
MAX_SWEEP_SEEDS = 10_000
"""The most seeds ``seeds`` takes (each is a trial per task and setting; a typo like ``0-99999999`` is refused
before it is expanded)."""
OWN_FIELDS = {"seed": "seeds", "steps": "steps", "task": "task", "algo": "algo", "init": "init"}
"""Keys that have their own sweep option (``SweepOptions`` field; not ``grid`` or ``set`` axes)."""


@dataclass(frozen=True)
class Trial:
    """One training run of a sweep: an ordinary ``train_on_task`` call (or a peer's run)."""

    task: str
    algo: str
    seed: int
    setting: tuple[tuple[str, str], ...] = ()
    """This trial's ``grid`` values (key, value as written), in axis order."""
    sets: tuple[str, ...] = ()
    """The sweep's ``set`` overrides (``key=value``) (the same for every trial)."""
    steps: int | None = None
    """Env steps (None: the task's default)."""
    entry: str = ""
    """Registry entry name (``entry_names``)."""

    @property
    def overrides(self) -> list[str]:
        """Override strings for ``train_on_task``: the sweep's, then this trial's grid values."""
        return [*self.sets, *(f"{k}={v}" for k, v in self.setting)]

    @property
    def label(self) -> str:
        """The setting (everything but the task and the seed), e.g. ``sql alpha=0.1 hidden=64,64``."""
        return setting_label(self.algo, self.setting)

    @property
    def key(self) -> str:
        """Unique within a sweep: ``task | setting | seed N``."""
        return f"{self.task} | {self.label} | seed {self.seed}"

    def to_dict(self) -> dict:
        return {**asdict(self), "setting": [list(p) for p in self.setting], "sets": list(self.sets)}

    @classmethod
    def from_dict(cls, d: dict) -> Trial:
        names = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        return cls(**{**d, "setting": tuple(tuple(p) for p in d.get("setting", ())),
                      "sets": tuple(d.get("sets", ()))})


def setting_label(algo: str, setting: tuple[tuple[str, str], ...] | list) -> str:
    return " ".join([algo, *(f"{k}={v}" for k, v in setting)])


def setting_slug(algo: str, setting: tuple[tuple[str, str], ...] | list) -> str:
    """A setting as an entry-name part: ``sql alpha=0.1 hidden=64,64`` -> ``sql-alpha0.1-hidden64x64``."""
    parts = [algo, *(f"{k}{v.replace(',', 'x')}" for k, v in setting)]
    text = "-".join(re.sub(r"[^A-Za-z0-9.+-]+", "-", p) for p in parts)
    return re.sub(r"-{2,}", "-", text).strip("-._+") or "setting"


# --------------------------------------------------------------------------- parsing
def parse_list(text: str, field: str) -> list[str]:
    """``a,b`` -> [a, b]; empty items and repeats are refused (a CsqlError naming ``field``, the option given)."""
    items = [x.strip() for x in str(text).split(",")]
    if not text or not str(text).strip() or any(not x for x in items):
        raise CsqlError(f"{text!r}: expected a comma-separated list with no empty items", field=field)
    dup = next((x for i, x in enumerate(items) if x in items[:i]), None)
    if dup is not None:
        raise CsqlError(f"{text!r}: {dup!r} is given twice", field=field)
    return items


def parse_seeds(text: str) -> list[int]:
    """``0-9`` (inclusive), ``0,3,5`` or both (``0-4,10``); a range that ends before it starts is refused, and so are
    more than ``MAX_SWEEP_SEEDS`` seeds (counted before a range is expanded)."""
    from composable_sql.seeding import MAX_SEED  # deferred: loads torch; this module imports without it

    spans: list[tuple[int, int]] = []
    for item in parse_list(str(text), "seeds"):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", item)
        if not m:
            raise CsqlError(f"{text!r}: {item!r} is not a seed or a range like 0-9", field="seeds")
        # a number too long for int() (Python refuses over 4300 digits) is out of range anyway
        lo, hi = (int(d.lstrip("0") or "0") if len(d.lstrip("0")) <= 20 else MAX_SEED + 1
                  for d in (m[1], m[2] if m[2] is not None else m[1]))
        if hi < lo:
            raise CsqlError(f"{text!r}: the range {item} ends before it starts (write {hi}-{lo})", field="seeds")
        if hi > MAX_SEED:
            raise CsqlError(f"{text!r}: seeds must be between 0 and {MAX_SEED}", field="seeds")
        spans.append((lo, hi))
    total = sum(hi - lo + 1 for lo, hi in spans)
    if total > MAX_SWEEP_SEEDS:
        raise CsqlError(f"{text!r}: {total} seeds; at most {MAX_SWEEP_SEEDS} seeds in one sweep", field="seeds")
    seeds: list[int] = []
    seen: set[int] = set()
    for lo, hi in spans:
        for s in range(lo, hi + 1):
            if s in seen:
                raise CsqlError(f"{text!r}: seed {s} is given twice", field="seeds")
            seen.add(s)
            seeds.append(s)
    return seeds


def _key(item: str, field: str) -> tuple[str, str]:
    """(key, values) of a ``grid`` or ``set`` item (``field``: which, for the error)."""
    key, (_, sep, values) = set_key(str(item)), str(item).partition("=")
    if not sep or not key:
        raise CsqlError(f"{item!r}: expected KEY=VALUE" + ("S (V1,V2,...)" if field == "grid" else ""), field=field)
    if not (key.isascii() and key.isidentifier()):  # config fields are; a line break in a message is not one line
        raise CsqlError(f"{item!r}: {key!r} is not a config field name (see csql config)", field=field)
    if key in OWN_FIELDS:
        raise CsqlError(f"{key}: give it with `{OWN_FIELDS[key]}`, its own option", field=field)
    return key, values


def parse_grid(items: list[str], list_fields: set[str]) -> list[tuple[str, list[str]]]:
    """``KEY=V1,V2`` -> (KEY, [V1, V2]); for list-valued fields (``list_fields``) ``;`` separates the values."""
    axes: list[tuple[str, list[str]]] = []
    for item in items:
        key, text = _key(item, "grid")
        sep = ";" if key in list_fields else ","
        values = [v.strip() for v in text.split(sep)]
        if not text.strip():
            raise CsqlError(f"{item!r}: no values (an empty grid axis); write {key}=V1{sep}V2", field="grid")
        if any(not v for v in values):
            raise CsqlError(f"{item!r}: an empty value between {sep!r} separators", field="grid")
        dup = next((v for i, v in enumerate(values) if v in values[:i]), None)
        if dup is not None:
            raise CsqlError(f"{item!r}: the value {dup!r} is given twice", field="grid")
        if key in (k for k, _ in axes):
            raise CsqlError(f"{key}: this axis is given twice; put all its values in one `grid` item", field="grid")
        axes.append((key, values))
    return axes


def parse_sets(items: list[str], grid_keys: set[str]) -> list[str]:
    """``set`` strings (``key=value``) as written (a key may not also be a ``grid`` axis)."""
    seen: set[str] = set()
    for item in items:
        key, _ = _key(item, "set")
        if key in grid_keys:
            raise CsqlError(f"{key}: {key} is also a `grid` axis; give it in one of them", field="set")
        if key in seen:
            raise CsqlError(f"{key}: given twice", field="set")
        seen.add(key)
    return list(items)


def list_fields(algos: list[str]) -> set[str]:
    """Config fields with tuple values (``hidden``) among our algos' configs: ``;`` separates their grid values."""
    from composable_sql.training.algos import get_algo  # deferred: loads torch; this module imports without it

    out: set[str] = set()
    for algo in algos:
        if algo in PEER_ALGOS:
            continue
        hints = typing.get_type_hints(get_algo(algo).config_cls)
        out |= {k for k, t in hints.items() if typing.get_origin(t) is tuple}
    return out


# --------------------------------------------------------------------------- expansion
def expand(tasks: list[str], algos: list[str], seeds: list[int], axes: list[tuple[str, list[str]]],
           sets: list[str], steps: int | None) -> list[Trial]:
    """Every trial, task by task, then algo, then setting, then seed; peers take no grid axes, and of the
    ``set`` overrides only the loop's (``eval_every``, ``eval_episodes``: where and how they are evaluated)."""
    from composable_sql.training.loop import TrainConfig  # deferred: loads torch; this module imports without it

    loop = set(asdict(TrainConfig()))
    peer_sets = tuple(s for s in sets if set_key(s) in loop)
    trials = []
    combos = [tuple(zip([k for k, _ in axes], vals, strict=True)) for vals in itertools.product(*(v for _, v in axes))]
    for task, algo in itertools.product(tasks, algos):
        for setting in ([()] if algo in PEER_ALGOS else combos):
            for seed in seeds:
                own = peer_sets if algo in PEER_ALGOS else tuple(sets)
                trials.append(Trial(task, algo, seed, setting, own, steps))
    if not trials:
        raise CsqlError("the sweep has no trials (give `task`, `seeds` and `algo`)")
    return entry_names(trials)


def entry_names(trials: list[Trial]) -> list[Trial]:
    """Each trial with its registry entry name ``<task>-<setting-slug>-s<seed>``; a slug that two settings share
    (or one too long for an entry name) gets a short hash of the setting, so no two trials share a name."""
    # deferred: loads torch; this module imports without it
    from composable_sql.storage.registry import MAX_NAME_LEN, entry_name_for_task, validate_name

    slugs: dict[str, set[str]] = {}
    for t in trials:
        slugs.setdefault(setting_slug(t.algo, t.setting), set()).add(t.label)
    out, names = [], set()
    for t in trials:
        slug = setting_slug(t.algo, t.setting)
        base, tail = entry_name_for_task(t.task), f"-s{t.seed}"
        digest = hashlib.sha1(t.label.encode()).hexdigest()[:8]
        if len(slugs[slug]) > 1:
            slug = f"{slug}-{digest}"
        room = MAX_NAME_LEN - len(base) - len(tail) - 1
        if len(slug) > room:
            slug = f"{slug[:max(room - 9, 1)].rstrip('-._+')}-{digest}"
        name = validate_name(f"{base}-{slug}{tail}")
        if name in names:  # cannot happen with distinct trials; kept as a guard
            raise CsqlError(f"two trials would share the registry entry {name!r}")
        names.add(name)
        out.append(replace(t, entry=name))
    return out
