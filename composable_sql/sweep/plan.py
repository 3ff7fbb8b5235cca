"""A sweep's plan: its options (flags or a TOML file with the same keys), every trial, all checked before Ray starts.

Each trial's configs are built by the library's own ``training.algos.prepare`` (the call ``csql train`` makes),
or, for a fine-tuning trial (``--init REF``), by ``training.finetune.plan_finetune`` (the call ``csql finetune``
makes, which also loads the init and checks it against the task), so a value those commands refuse is refused here,
for the first trial that has it, before anything runs.

``--init A,B,scratch``: the inits are the sweep's first grid axis (``init``), so every other axis and every seed runs
from each of them, and a trial's setting names its init (``sql init=explore-sql-s0@1``). A registry name is resolved
in the sweep's ``--registry`` to ``name@version`` when the plan is made (a rerun finds the same version); a policy
folder or ``.pt`` file becomes its absolute path; ``scratch`` is an ordinary soft Q-learning trial from fresh networks
(``csql train``), the comparison a fine-tuning sweep needs.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import tomllib

from composable_sql.config_fields import set_key
from composable_sql.errors import CsqlError, one_line
from composable_sql.runtime import max_threads
from composable_sql.storage.paths import check_registry_root, check_writable
from composable_sql.sweep.grid import (
    PEER_ALGOS,
    Trial,
    expand,
    list_fields,
    parse_grid,
    parse_list,
    parse_seeds,
    parse_sets,
)
from composable_sql.sweep.peers import check_peer
from composable_sql.sweep.store import is_uri
from composable_sql.tasks import get_task

OPTION_KEYS = ("task", "seeds", "algo", "grid", "set", "steps", "out", "registry", "cpus", "threads_per_trial",
               "address", "max_failures", "mujoco_gl", "prefill", "init")
"""The keys of ``--config FILE.toml`` (the flags' names, ``-`` or ``_``), the fields of ``SweepOptions``: a CsqlError
about one names it as its ``field`` (the CLI shows its flag)."""
OUT_REQUIRED = "DIR is required (the sweep's folder, or a URI Ray's storage accepts)"


@dataclass
class SweepOptions:
    """What the user asked for, as the flags spell it."""

    task: str = "multigoal"
    seeds: str = "0"
    algo: str = "sql"
    grid: list[str] = field(default_factory=list)
    set: list[str] = field(default_factory=list)
    steps: int | None = None
    out: str = ""
    registry: str | None = None
    cpus: int | None = None
    threads_per_trial: int = 1
    address: str | None = None
    max_failures: int = 2
    mujoco_gl: str | None = None
    prefill: bool = True
    """Pre-fill the replay with the task's packaged exploration data where it has one, as ``csql train`` does."""
    init: str | None = None
    """Fine-tune from these pretrained policies, comma-separated (registry entries, policy folders, ``.pt`` files;
    ``scratch``: train from fresh networks); None: training trials only."""


INIT = "init"
"""The grid axis of ``--init``: a trial's init, as its setting names it."""
SCRATCH = "scratch"
"""The ``--init`` value of a trial trained from scratch (a registry entry of that name: write ``scratch@N``)."""
FINETUNE_ALGO = "sql"
"""The learner of fine-tuning trials (``csql finetune`` fine-tunes with soft Q-learning) and of their scratch runs."""


def trial_init(trial: Trial) -> str | None:
    """The trial's init as its setting names it (``scratch`` included); None for a training sweep's trial."""
    return dict(trial.setting).get(INIT)


def is_finetune(trial: Trial) -> bool:
    """Whether the trial fine-tunes a pretrained policy (``csql finetune``) rather than training (``csql train``)."""
    return trial_init(trial) not in (None, SCRATCH)


def learner_overrides(trial: Trial) -> list[str]:
    """The trial's ``--set`` strings for the library call: the sweep's ``--set``, then its grid values but the init."""
    return [*trial.sets, *(f"{k}={v}" for k, v in trial.setting if k != INIT)]


@dataclass
class SweepPlan:
    """Checked options and every trial; ``out`` is absolute (or a URI), ``registry`` absolute."""

    trials: list[Trial]
    out: str
    registry: str
    cpus: int | None
    threads: int
    address: str | None
    max_failures: int
    mujoco_gl: str
    prefill: bool = True
    notes: list[str] = field(default_factory=list)

    def fingerprint(self) -> dict:
        """What a rerun must share with the stored sweep to resume it (resources and address may differ)."""
        return {"trials": [t.to_dict() for t in self.trials], "registry": self.registry, "prefill": self.prefill,
                "threads": self.threads}


# --------------------------------------------------------------------------- options
def _text(value, key: str) -> str:
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        raise CsqlError(f": {key} must be a string or a number (got {value!r})", field="config")
    return str(value)


def _value_text(value, key: str) -> str:
    """A TOML value as the flags write it: true/false, numbers, and lists as ``a,b``."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list):
        return ",".join(_value_text(v, key) for v in value)
    return _text(value, key)


def options_from_toml(path: Path) -> dict:
    """``--config FILE.toml``: the flags' keys; lists may be TOML arrays, ``grid`` and ``set`` TOML tables."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as e:
        raise CsqlError(f"{path}: cannot read it ({e.strerror or e})", field="config") from None
    except tomllib.TOMLDecodeError as e:
        raise CsqlError(f"{path}: not valid TOML ({one_line(e)})", field="config") from None
    out: dict = {}
    for raw, value in data.items():
        key = raw.replace("-", "_")
        if key not in OPTION_KEYS:
            raise CsqlError(f"{path}: unknown key {raw!r}; keys are {', '.join(OPTION_KEYS)}", field="config")
        if key in ("task", "algo", "seeds", "init"):
            out[key] = ",".join(_text(v, key) for v in value) if isinstance(value, list) else _text(value, key)
        elif key in ("grid", "set"):
            out[key] = _table(value, key, path)
        elif key == "prefill":
            if not isinstance(value, bool):
                raise CsqlError(f"{path}: prefill must be true or false (got {value!r})", field="config")
            out[key] = value
        elif key in ("steps", "cpus", "threads_per_trial", "max_failures"):
            if isinstance(value, bool) or not isinstance(value, int):
                raise CsqlError(f"{path}: {raw} must be an integer (got {value!r})", field="config")
            out[key] = value
        else:
            out[key] = _text(value, key)
    return out


def _table(value, key: str, path: Path) -> list[str]:
    """``grid = {alpha = [0.1, 0.3], hidden = [[64, 64], [128, 128]]}`` -> ["alpha=0.1,0.3", "hidden=64,64;128,128"];
    ``set = {batch_size = 256}`` -> ["batch_size=256"]; a list of ``"k=v"`` strings is taken as is."""
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return list(value)
    if not isinstance(value, dict):
        raise CsqlError(f"{path}: {key} must be a table (or a list of \"KEY=VALUE\" strings)", field="config")
    items = []
    for k, v in value.items():
        if key == "grid":
            vals = v if isinstance(v, list) else [v]
            nested = any(isinstance(x, list) for x in vals)
            items.append(f"{k}=" + (";" if nested else ",").join(_value_text(x, k) for x in vals))
        else:
            items.append(f"{k}={_value_text(v, k)}")
    return items


def merge_options(flags: dict, file: dict | None) -> SweepOptions:
    """Flags given (not None) and the file's keys; a key in both is refused (it would be unclear which counts)."""
    merged = {}
    for key in OPTION_KEYS:
        given, in_file = flags.get(key), (file or {}).get(key)
        if given not in (None, []) and in_file is not None:
            raise CsqlError("is given both in `config` and as a flag; give it once", field=key)
        value = given if given not in (None, []) else in_file
        if value is not None:
            merged[key] = value
    return SweepOptions(**merged)


# --------------------------------------------------------------------------- checks
def _registry_path(opts: SweepOptions) -> Path:
    """Where the trials' entries go, and where ``--init`` names are looked up: ``--registry``, else OUT/registry."""
    if opts.registry:
        return Path(opts.registry).expanduser().absolute()
    if not opts.out or not opts.out.strip():
        raise CsqlError(OUT_REQUIRED, field="out")
    if is_uri(opts.out):
        raise CsqlError(f"{opts.out} is a URI; give `registry` DIR (a folder every node can write to)", field="out")
    return Path(opts.out.removeprefix("file://")).expanduser().absolute() / "registry"


def _check_places(opts: SweepOptions) -> tuple[str, str]:
    if not opts.out or not opts.out.strip():
        raise CsqlError(OUT_REQUIRED, field="out")
    if is_uri(opts.out):
        if opts.registry is None:
            raise CsqlError(f"{opts.out} is a URI; give `registry` DIR (a folder every node can write to)",
                            field="out")
        out = opts.out
    else:
        path = Path(opts.out.removeprefix("file://")).expanduser().absolute()
        check_writable(path, "out", folder=True)
        out = str(path)
    reg_path = _registry_path(opts)
    check_registry_root(reg_path, write=True)
    return out, str(reg_path)


def _check_resources(opts: SweepOptions) -> None:
    if not 1 <= opts.threads_per_trial <= max_threads():
        raise CsqlError(f"must be between 1 and {max_threads()} (got {opts.threads_per_trial})",
                        field="threads_per_trial")
    if opts.cpus is not None:
        if opts.cpus < 1:
            raise CsqlError(f"must be >= 1 (got {opts.cpus})", field="cpus")
        if opts.address or os.environ.get("RAY_ADDRESS"):
            raise CsqlError("sizes the local Ray; a cluster's CPUs are set where it starts (ray start --num-cpus N)",
                            field="cpus")
        if opts.cpus < opts.threads_per_trial:
            raise CsqlError(f"{opts.cpus} < `threads_per_trial` {opts.threads_per_trial}: no trial fits",
                            field="cpus")
    if opts.max_failures < 0:
        raise CsqlError(f"must be >= 0 (got {opts.max_failures})", field="max_failures")
    if opts.steps is not None and opts.steps <= 0:
        raise CsqlError(f"must be a positive number of env steps (got {opts.steps})", field="steps")


def _check_fields(algos: list[str], keys: list[tuple[str, str]]) -> None:
    """Every ``grid``/``set`` key is a learner or loop field of each of our algos (the peers take none); ``keys``:
    (the option, the key)."""
    from composable_sql.training.algos import get_algo  # deferred: loads torch; this module imports without it
    from composable_sql.training.loop import TrainConfig  # deferred: loads torch; this module imports without it

    loop = set(asdict(TrainConfig())) - {"steps", "seed"}
    for algo in algos:
        if algo in PEER_ALGOS:
            continue
        own = set(asdict(get_algo(algo).config_cls()))
        for option, key in keys:
            if key not in own | loop:
                raise CsqlError(f"{key}: unknown field of algo {algo} (see `csql config --algo {algo}`)",
                                field=option)


def check_trial(trial: Trial):
    """(spec, algo, cfg, tcfg) of one training trial (a scratch one included), from ``prepare``; a refusal names the
    trial. Fine-tuning trials: :func:`check_finetune`."""
    # deferred: loads torch; this module imports without it
    from composable_sql.training.algos import build_configs, get_algo, prepare

    try:
        if trial.algo in PEER_ALGOS:
            spec = get_task(trial.task)
            if spec.action != "continuous":
                raise CsqlError(f"{trial.algo} is for continuous actions; task {trial.task!r} has {spec.action}")
            _, tcfg = build_configs(spec, get_algo("sql"), trial.steps, trial.seed, None, list(trial.sets))
            return spec, None, None, tcfg
        spec, algo_obj, cfg, tcfg, _ = prepare(trial.task, trial.algo, trial.steps, trial.seed, None,
                                               learner_overrides(trial), None, "cpu")
        return spec, algo_obj, cfg, tcfg
    except CsqlError as e:
        raise CsqlError(f"trial {trial.key}: {e.referenced()}") from None


def check_finetune(trial: Trial, registry: str, loop: dict | None = None):
    """The ``FinetunePlan`` of a fine-tuning trial: ``plan_finetune`` as ``csql finetune --init REF`` calls it (the
    schedule at its defaults: alpha from the init's to 0.001 over half the run's updates), the init looked up in
    ``registry``; ``loop``: loop values under the trial's ``--set`` ones. A refusal names the trial."""
    from composable_sql.training.finetune import plan_finetune  # deferred: loads torch; this module imports without it

    try:
        return plan_finetune(trial_init(trial), trial.task, trial.steps, trial.seed, overrides=learner_overrides(trial),
                             train_overrides=loop, device="cpu", registry=registry)
    except CsqlError as e:
        raise CsqlError(f"trial {trial.key}: {e.referenced()}") from None


def resolve_init(text: str, registry: Path) -> str:
    """An ``--init`` value as the trials take it: ``scratch``; a policy folder or ``.pt`` file as its absolute path;
    a registry ``name`` or ``name@v`` of ``registry`` as ``name@version``. Anything else is refused in one line."""
    # deferred: loads torch; this module imports without it
    from composable_sql.storage.registry import Registry, is_ref, parse_ref

    if text == SCRATCH:
        return text
    path = Path(text).expanduser()
    if path.is_dir() or path.is_file():
        return str(path.absolute())
    if path.suffix == ".pt":
        raise CsqlError(f"{text}: no .pt file there", field="init")
    if not is_ref(text):
        raise CsqlError(f"{text}: no policy folder there, and not a registry entry name", field="init")
    name = parse_ref(text)[0]
    reg = Registry(registry)
    if not reg.versions(name):
        raise CsqlError(f"{text}: no policy folder or .pt file there, and no entry {name!r} in the sweep's "
                        f"registry {registry} (give `registry`, the registry that holds it)", field="init")
    try:
        folder = reg.resolve(text)
    except CsqlError as e:
        raise CsqlError(f"{text}: {e.referenced()}", field="init") from None
    return f"{name}@{int(folder.name)}"


def _check_inits(opts: SweepOptions, algos: list[str]) -> list[str]:
    """The resolved ``init`` values (empty: a training sweep); ``init`` as a grid or set key is refused, and so
    are ``hidden`` and ``alpha`` in a fine-tuning sweep."""
    if opts.init is not None and algos != [FINETUNE_ALGO]:
        raise CsqlError(f"fine-tunes with soft Q-learning, as csql finetune does: `algo` must be "
                        f"{FINETUNE_ALGO} (got {','.join(algos)})", field="init")
    for option, items in (("grid", opts.grid), ("set", opts.set)):
        for item in items:
            key = set_key(str(item))
            if key == INIT:
                raise CsqlError("init: give the inits with `init` A,B (its own option; scratch: from fresh "
                                "networks)", field=option)
            if opts.init is not None and key == "hidden":
                raise CsqlError("hidden: a fine-tuning trial's networks come from its init and cannot be "
                                "resized", field=option)
            if opts.init is not None and key == "alpha":
                raise CsqlError("alpha: a fine-tuning trial's alpha starts at its init's and anneals to "
                                "0.001 over half the run (csql finetune's schedule)", field=option)
    if opts.init is None:
        return []
    registry = _registry_path(opts)
    inits = [resolve_init(x, registry) for x in parse_list(opts.init, "init")]
    dup = next((x for i, x in enumerate(inits) if x in inits[:i]), None)
    if dup is not None:
        raise CsqlError(f"{opts.init}: {dup} is given twice", field="init")
    return inits


def _note_no_updates(notes: list[str], trial: Trial, tcfg) -> None:
    """A warning (once per setting and task) when the trial's run ends before its first gradient update."""
    if tcfg.steps <= tcfg.learning_starts:
        note = (f"warning: {trial.label} on {trial.task}: steps {tcfg.steps} <= learning_starts "
                f"{tcfg.learning_starts}: no gradient update will happen")
        if note not in notes:
            notes.append(note)


def build_plan(opts: SweepOptions) -> SweepPlan:
    """Parse, expand and check everything; nothing is started."""
    from composable_sql.training.algos import get_algo  # deferred: loads torch; this module imports without it

    _check_resources(opts)
    tasks = parse_list(opts.task, "task")
    algos = parse_list(opts.algo, "algo")
    seeds = parse_seeds(opts.seeds)
    for task in tasks:
        get_task(task)  # an unknown task is named before anything else
    for algo in algos:
        if algo in PEER_ALGOS:
            check_peer(algo)
        else:
            get_algo(algo)
    inits = _check_inits(opts, algos)
    axes = parse_grid(opts.grid, list_fields(algos))
    sets = parse_sets(opts.set, {k for k, _ in axes})
    _check_fields(algos, [*(("grid", k) for k, _ in axes), *(("set", set_key(s)) for s in sets)])
    trials = expand(tasks, algos, seeds, [*([(INIT, inits)] if inits else []), *axes], sets, opts.steps)
    notes = []
    checked: dict[tuple[str, str], object] = {}
    for trial in trials:
        if is_finetune(trial):
            if (trial.task, trial.label) not in checked:  # the init is loaded once per task and setting
                checked[trial.task, trial.label] = check_finetune(trial, str(_registry_path(opts))).tcfg
            _note_no_updates(notes, trial, checked[trial.task, trial.label])
            continue
        _, algo_obj, _, tcfg = check_trial(trial)
        if algo_obj is not None and algo_obj.replay:
            _note_no_updates(notes, trial, tcfg)
    if any(a in PEER_ALGOS for a in algos) and (axes or sets):
        notes.append(f"note: {', '.join(a for a in algos if a in PEER_ALGOS)} trials run with their own defaults; "
                     "--grid and the learner's --set fields apply to ours only (the peers are evaluated at the same "
                     "steps and episodes: eval_every, eval_episodes)")
    packaged = [t for t in tasks if getattr(get_task(t), "default_prefill", None)]
    if opts.prefill and packaged and (not inits or SCRATCH in inits):
        who = "scratch trials" if inits else "trials of ours"
        notes.append(f"note: {who} on {', '.join(packaged)} start with the task's packaged replay pre-fill, "
                     "as csql train does (--no-prefill: an empty replay)" +
                     ("; fine-tuning trials start with an empty replay, as csql finetune does" if inits else ""))
    out, registry = _check_places(opts)
    mujoco_gl = opts.mujoco_gl or os.environ.get("MUJOCO_GL") or "egl"
    return SweepPlan(trials, out, registry, opts.cpus, opts.threads_per_trial, opts.address, opts.max_failures,
                     mujoco_gl, opts.prefill, notes)
