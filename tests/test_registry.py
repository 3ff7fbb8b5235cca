"""The policy registry: versions, refs, atomic and concurrent saves, hashes, .pt exchange, CLI, golden entry."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from composable_sql.cli.main import app
from composable_sql.errors import CsqlError
from composable_sql.models.discrete_policies import CoordQPolicy, TabularPolicy
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.storage.policy_folder import STATES_FILE, WEIGHTS_FILE, load_replay_states
from composable_sql.storage.registry import (
    MAX_ENTRY_BYTES,
    Registry,
    default_root,
    entry_name_for_task,
    folder_size,
    load_any,
    parse_ref,
    resolve_root,
    validate_name,
)
from tests.helpers import TINY_SQL

REPO = Path(__file__).resolve().parents[1]
GOLDEN = Path(__file__).parent / "golden"
runner = CliRunner()


def energy(seed: int = 0, hidden=(8, 8)) -> EnergyPolicy:
    torch.manual_seed(seed)
    return EnergyPolicy(2, 2, hidden, alpha=1.0, gamma=0.9)


def states(n: int = 20, dim: int = 2, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, dim)).astype(np.float32)


@pytest.fixture
def reg(tmp_path) -> Registry:
    return Registry(tmp_path / "reg")


def flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def same_behaviour(a, b) -> None:
    """Continuous: same sampler output for the same noise; discrete: same pi(.|s)."""
    if isinstance(a, EnergyPolicy):
        obs, xi = torch.randn(7, 2), torch.randn(7, 2)
        with torch.no_grad():
            torch.testing.assert_close(a.sampler(obs, xi), b.sampler(obs, xi), rtol=0, atol=0)
            torch.testing.assert_close(a.q_value(obs, xi.tanh()), b.q_value(obs, xi.tanh()), rtol=0, atol=0)
    else:
        cells = torch.arange(a.n_states)
        torch.testing.assert_close(a.probs(cells), b.probs(cells), rtol=0, atol=0)


# --------------------------------------------------------------------------- names, refs, root
def test_versions_count_up_and_a_bare_name_resolves_to_the_latest(reg):
    for i in range(3):
        name, version, path = reg.save("reach-left", energy(i), {"kind": "trained", "i": i})
        assert (name, version) == ("reach-left", i + 1) and path == reg.root / "reach-left" / str(i + 1)
    assert reg.resolve("reach-left") == reg.root / "reach-left" / "3"
    assert reg.resolve("reach-left@2") == reg.root / "reach-left" / "2"
    assert reg.show("reach-left")["i"] == 2 and reg.show("reach-left@1")["i"] == 0
    card = reg.show("reach-left@latest")
    assert (card["name"], card["version"], card["registry_schema"]) == ("reach-left", 3, 1)


@pytest.mark.parametrize("name, folder", [("mw/reach-v3", "mw__reach-v3"),
                                          ("reach-left+avoid-obstacle", "reach-left+avoid-obstacle"),
                                          ("a/b/c_d.1", "a__b__c_d.1")])
def test_names_with_slash_and_plus_map_to_safe_folders_and_back(reg, name, folder):
    entry = reg.save(name, energy(), {"kind": "trained"})
    assert entry.path == reg.root / folder / "1"
    assert reg.names() == [name] and reg.list()[0]["ref"] == f"{name}@1"
    assert reg.load(name)[1]["name"] == name


@pytest.mark.parametrize("bad", ["", "../x", "a__b", "a@b", ".hidden", "a/", "/abs", "a b", "a_/b", "_a", "x" * 121])
def test_invalid_names_are_refused_with_a_clear_error(reg, bad):
    with pytest.raises(CsqlError, match="invalid entry name"):
        reg.save(bad, energy(), {"kind": "trained"})
    assert not reg.root.exists()


@pytest.mark.parametrize("ref", ["x@0", "x@01", "x@abc", "x@-1", "x@"])
def test_bad_versions_in_refs_are_refused(ref):
    with pytest.raises(CsqlError, match="invalid version"):
        parse_ref(ref)


def test_default_entry_names_come_from_the_task():
    assert entry_name_for_task("multigoal") == "multigoal"
    assert entry_name_for_task("mw/reach-v3") == "mw/reach-v3"
    assert entry_name_for_task("maze:/tmp/my maze.txt") == "maze-my-maze"
    assert validate_name(entry_name_for_task("weird__task@x")) == "weird_task-x"


def test_unknown_names_and_versions_are_clear_errors(reg):
    with pytest.raises(CsqlError, match="no entry named 'nope' .*the registry is empty"):
        reg.resolve("nope")
    reg.save("a", energy(), {"kind": "trained"})
    with pytest.raises(CsqlError, match=r"no entry named 'nope' .*\(entries: a\)"):
        reg.load("nope")
    with pytest.raises(CsqlError, match=r"a has no version 5 .*\(versions: 1\)"):
        reg.load("a@5")


def test_root_is_the_option_then_the_env_var_then_the_checkout_store(monkeypatch, tmp_path):
    monkeypatch.setenv("CSQL_REGISTRY", str(tmp_path / "env"))
    assert resolve_root(tmp_path / "opt") == tmp_path / "opt"
    assert resolve_root(None) == tmp_path / "env" and Registry().root == tmp_path / "env"
    monkeypatch.delenv("CSQL_REGISTRY")
    assert resolve_root(None) == default_root() == REPO / "policies"


def test_remove_needs_a_version_and_versions_are_never_reused(reg):
    for i in range(2):
        reg.save("a", energy(i), {"kind": "trained"})
    with pytest.raises(CsqlError, match="refusing to remove 'a' without a version: write a@VERSION"):
        reg.remove("a")
    assert reg.versions("a") == [1, 2]
    assert reg.remove("a@2").ref == "a@2"
    assert reg.versions("a") == [1]
    assert reg.save("a", energy(), {"kind": "trained"}).version == 3
    reg.remove("a@1")
    reg.remove("a@3")
    assert reg.names() == [] and reg.list() == []
    assert reg.save("a", energy(), {"kind": "trained"}).version == 4
    with pytest.raises(CsqlError, match="no version 9"):
        reg.remove("a@9")


def test_temp_folders_and_stray_files_are_not_entries(reg):
    reg.save("a", energy(), {"kind": "trained"})
    (reg.root / ".tmp-123-abc").mkdir()
    (reg.root / ".tmp-123-abc" / "card.json").write_text("{}")
    (reg.root / "a" / ".tmp-x").mkdir()
    (reg.root / "a" / "notes").mkdir()
    (reg.root / "a" / "01").mkdir()
    (reg.root / "README").write_text("x")
    assert [r["ref"] for r in reg.list()] == ["a@1"]
    assert reg.verify() == [("a@1", True, "ok")]


# --------------------------------------------------------------------------- round trips and sizes
def _policy_of(cls: str):
    torch.manual_seed(0)
    if cls == "EnergyPolicy":
        return energy(), states()
    if cls == "TabularPolicy":
        return TabularPolicy(6, 4, alpha=0.1, gamma=0.9, q=np.random.default_rng(0).normal(size=(6, 4))), None
    return CoordQPolicy(6, 4, height=2, width=3, hidden=(8,), alpha=0.1, gamma=0.9, fourier=1), None


@pytest.mark.parametrize("cls", ["EnergyPolicy", "TabularPolicy", "CoordQPolicy"])
@pytest.mark.parametrize("kind", ["trained", "composed", "finetuned"])
def test_round_trip_of_every_kind_through_folder_and_pt(reg, tmp_path, kind, cls):
    policy, obs = _policy_of(cls)
    parents = [] if kind == "trained" else ["reach-left@1", "avoid-obstacle@2"]
    card = {"kind": kind, "task": "t", "parents": parents, "weights": [0.5, 0.5]}
    entry = reg.save("thing", policy, card, obs)
    loaded, got = reg.load("thing")
    assert type(loaded) is type(policy) and got["policy_class"] == cls
    assert (got["kind"], got["parents"], got["weights"], got["name"], got["version"]) == (kind, parents, [0.5, 0.5],
                                                                                          "thing", 1)
    same_behaviour(policy, loaded)
    if obs is not None:
        np.testing.assert_array_equal(load_replay_states(entry.path), obs)
    pt = reg.export("thing", tmp_path / "thing.pt")
    again = reg.import_(pt, name="copy")
    loaded2, card2 = reg.load(again.ref)
    same_behaviour(policy, loaded2)
    assert (card2["kind"], card2["parents"], card2["name"]) == (kind, parents, "copy")
    assert card2["imported_from"]["ref"] == "thing@1"
    assert card2["files"] == got["files"]  # same bytes, same hashes


def test_state_sample_is_cut_so_the_entry_stays_under_the_limit(tmp_path):
    small = Registry(tmp_path / "r", max_entry_bytes=260_000)
    # weights: Q 2x8 + 8 + 2x8 + 8x8 + 8 + 8 + 1 = 121 floats, sampler 2x8 + 8 + 2x8 + 8x8 + 8 + 2x8 + 2 = 130:
    # 251 x 4 = 1004 bytes; 260 000 - 200 000 card allowance - 1004 = 58 996 bytes = 7374 whole rows of 8 bytes
    policy = energy()
    entry = small.save("a", policy, {"kind": "trained"}, states(20_000))
    card = small.show("a")
    kept = card["replay_state_sample"]["kept"]
    assert kept == 7374 and card["replay_state_sample"]["offered"] == 20_000
    np.testing.assert_array_equal(load_replay_states(entry.path), states(20_000)[:kept])
    assert "replay_state_sample" not in small.show(small.save("b", policy, {}, states(100)).ref)


def test_an_oversized_transition_sample_is_cut_to_random_rows_and_the_states_get_the_rest(tmp_path):
    from composable_sql.storage.policy_folder import load_replay_transitions
    from composable_sql.storage.registry import TRANSITION_SHARE

    small = Registry(tmp_path / "r", max_entry_bytes=260_000)
    policy = energy()
    n = 20_000  # 28 bytes a row (obs 2, act 2, next_obs 2, terminated 1; float32): 560 kB offered
    rows = np.arange(n, dtype=np.float32)
    trans = {"obs": np.stack([rows, -rows], 1), "act": np.zeros((n, 2), np.float32),
             "next_obs": np.stack([rows + 1, -rows], 1), "terminated": np.zeros(n, np.float32)}
    entry = small.save("a", policy, {"kind": "trained"}, states(20_000), transitions=trans)
    card = small.show("a")
    kept = card["replay_transition_sample"]["kept"]
    # the budget is 58 996 bytes (test_state_sample_is_cut_...); 70% of it is 41 297 bytes = 1474 rows of 28 bytes;
    # the states get the rest, 58 996 - 1474 x 28 = 17 724 bytes = 2215 rows of 8 bytes
    assert TRANSITION_SHARE == 0.7
    assert kept == 1474 and card["replay_transition_sample"]["offered"] == n
    assert card["replay_state_sample"]["kept"] == 2215
    got = load_replay_transitions(entry.path)
    first = got["obs"][:, 0]
    assert len(first) == kept and np.all(np.diff(first) > 0)  # distinct rows, in their order
    assert first[-1] > n / 2  # a random subset, not the first rows (a union's second parent survives)
    np.testing.assert_array_equal(got["next_obs"][:, 0], first + 1)  # rows stay whole
    assert 0 < card["replay_state_sample"]["kept"] < 20_000  # the states fill what is left
    assert folder_size(entry.path) < 260_000
    assert "replay_transition_sample" not in small.show(small.save("b", policy, {}, states(10), transitions={
        k: v[:10] for k, v in trans.items()}).ref)


def test_a_default_sized_trained_entry_is_far_under_5_mb(reg):
    """Default multigoal: 2x128 Q and sampler, 2000 replay states (measured: ~160 kB)."""
    entry = reg.save("multigoal", energy(hidden=(128, 128)), {"kind": "trained"}, states(2000))
    assert folder_size(entry.path) < 200_000
    # a 60-D task with 256-unit nets and a huge sample is cut to the limit
    torch.manual_seed(0)
    big = EnergyPolicy(60, 8, (256, 256), alpha=0.1, gamma=0.99)
    entry = reg.save("big", big, {"kind": "trained"}, states(100_000, dim=60))
    assert folder_size(entry.path) < MAX_ENTRY_BYTES
    assert reg.show("big")["replay_state_sample"]["kept"] > 10_000


# --------------------------------------------------------------------------- corruption
@pytest.mark.parametrize("payload", [WEIGHTS_FILE, STATES_FILE])
def test_a_flipped_byte_in_a_payload_is_caught_by_verify_and_by_load(reg, payload):
    reg.save("a", energy(0), {"kind": "trained"}, states())
    entry = reg.save("a", energy(1), {"kind": "trained"}, states())
    flip_byte(entry.path / payload)
    result = dict((r, (ok, msg)) for r, ok, msg in reg.verify())
    assert result["a@1"] == (True, "ok")
    ok, msg = result["a@2"]
    assert not ok and f"payload {payload} is corrupt" in msg
    assert [ok for _, ok, _ in reg.verify("a@2")] == [False]
    with pytest.raises(CsqlError, match=f"{payload} is corrupt"):
        reg.load("a")
    reg.load("a@1")


def test_a_card_naming_another_entry_fails_verify(reg):
    entry = reg.save("a", energy(), {"kind": "trained"})
    card = json.loads((entry.path / "card.json").read_text())
    card["name"] = "b"
    (entry.path / "card.json").write_text(json.dumps(card))
    [(ref, ok, msg)] = reg.verify("a")
    assert not ok and "the card says b@1 but the folder is a@1" in msg


# --------------------------------------------------------------------------- processes
def _child(tmp_path: Path, body: str) -> subprocess.Popen:
    script = tmp_path / f"child_{time.monotonic_ns()}.py"
    script.write_text(textwrap.dedent(body))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


WRITER = """
    import sys, time, torch
    from pathlib import Path
    torch.set_num_threads(1)
    from composable_sql.models.energy_policy import EnergyPolicy
    from composable_sql.storage.registry import Registry
    reg = Registry({root!r})
    policies = []
    for i in range(20):
        torch.manual_seed(i)
        policies.append(EnergyPolicy(2, 2, (8, 8), 1.0, 0.9))
    print("READY", flush=True)
    while not Path({go!r}).exists():  # both writers start saving at the same moment
        time.sleep(0.001)
    for i, policy in enumerate(policies):
        e = reg.save("shared", policy, {{"kind": "trained", "writer": {w}, "i": i}})
        print(e.version, flush=True)
        time.sleep(0.02)  # spread the saves over ~0.4 s so the two writers overlap even on a busy machine
"""


def test_two_processes_saving_20_times_each_leave_40_valid_entries(tmp_path):
    root, go = tmp_path / "reg", tmp_path / "go"
    procs = [_child(tmp_path, WRITER.format(root=str(root), go=str(go), w=w)) for w in range(2)]
    for p in procs:
        assert p.stdout.readline().strip() == "READY", p.stderr.read()[-800:]
    go.touch()
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    given = sorted(int(v) for out, _ in outs for v in out.split())
    assert given == list(range(1, 41))  # no version handed out twice
    reg = Registry(root)
    assert reg.versions("shared") == list(range(1, 41))
    results = reg.verify()
    assert len(results) == 40 and all(ok for _, ok, _ in results)
    cards = [reg.show(f"shared@{v}") for v in range(1, 41)]
    assert sorted((c["writer"], c["i"]) for c in cards) == [(w, i) for w in range(2) for i in range(20)]
    writers = [c["writer"] for c in cards]
    assert writers != sorted(writers) and writers != sorted(writers, reverse=True)  # the saves did interleave
    assert not [p for p in root.iterdir() if ".tmp-" in p.name]


PAUSE_IN = {
    # after weights.safetensors is written, before the card: the payload phase
    "payload": ("composable_sql.storage.policy_folder", "save_file"),
    # after a version is chosen, under the lock, before the rename
    "lock": ("composable_sql.storage.registry", "_set_card_version"),
}

KILLED = """
    import importlib, time, torch
    torch.set_num_threads(1)
    from composable_sql.models.energy_policy import EnergyPolicy
    from composable_sql.storage.registry import Registry
    mod = importlib.import_module({module!r})
    orig = getattr(mod, {attr!r})
    def paused(*a, **k):
        orig(*a, **k)
        print("PAUSED", flush=True)
        time.sleep(60)
    setattr(mod, {attr!r}, paused)
    Registry({root!r}).save("a", EnergyPolicy(2, 2, (8, 8), 1.0, 0.9), {{"kind": "trained"}})
"""


@pytest.mark.parametrize("phase", sorted(PAUSE_IN))
def test_sigkill_in_the_middle_of_a_save_leaves_no_partial_entry(tmp_path, phase):
    reg = Registry(tmp_path / "reg", lock_timeout=20)
    reg.save("a", energy(), {"kind": "trained"})
    module, attr = PAUSE_IN[phase]
    proc = _child(tmp_path, KILLED.format(module=module, attr=attr, root=str(reg.root)))
    try:
        line = proc.stdout.readline()
        assert line.strip() == "PAUSED", proc.stderr.read()[-800:]
        assert any(".tmp-" in p.name for p in reg.root.iterdir())  # caught mid-save
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert [r["ref"] for r in reg.list()] == ["a@1"]
    assert reg.verify() == [("a@1", True, "ok")]
    assert reg.save("a", energy(1), {"kind": "trained"}).version == 2  # the lock died with the process


LOOPER = """
    import torch
    torch.set_num_threads(1)
    from composable_sql.models.energy_policy import EnergyPolicy
    from composable_sql.storage.registry import Registry
    reg = Registry({root!r})
    policy = EnergyPolicy(2, 2, (512, 512), 1.0, 0.9)
    while True:
        print(reg.save("big", policy, {{"kind": "trained"}}).version, flush=True)
"""


@pytest.mark.parametrize("delay", [0.07, 0.29])
def test_sigkill_at_a_random_moment_of_a_save_loop_leaves_only_whole_entries(tmp_path, delay):
    """Killed ``delay`` s after the first save (fixed delays, so a failure names its case; where in a save the kill
    lands still depends on scheduling, which is the point)."""
    root = tmp_path / "reg"
    proc = _child(tmp_path, LOOPER.format(root=str(root)))
    try:
        assert proc.stdout.readline().strip() == "1", proc.stderr.read()[-800:]
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=20)
    finally:
        proc.kill()
    reg = Registry(root)
    results = reg.verify()
    assert results and all(ok for _, ok, _ in results), results
    assert reg.versions("big") == list(range(1, len(results) + 1))


# --------------------------------------------------------------------------- .pt exchange
def test_an_export_is_plain_tensors_and_strings_loadable_with_weights_only(reg, tmp_path):
    reg.save("a", energy(), {"kind": "trained"}, states())
    pt = reg.export("a", tmp_path / "a.pt")
    blob = torch.load(pt, weights_only=True)
    assert set(blob) == {"csql_export", "card", "weights", "replay_states"} and blob["csql_export"] == 1
    assert json.loads(blob["card"])["name"] == "a"
    assert all(isinstance(v, torch.Tensor) for v in blob["weights"].values())
    np.testing.assert_array_equal(blob["replay_states"].numpy(), states())
    with pytest.raises(CsqlError, match="already exists"):
        reg.export("a", pt)
    with pytest.raises(CsqlError, match="must end in .pt"):
        reg.export("a", tmp_path / "a.bin")
    assert reg.import_(pt).ref == "a@2"  # default: the exported name


class _Payload:
    """Unpickling this runs ``open(marker, "w")``: it creates the marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_pt_carrying_a_pickled_object_is_refused_without_running_it(reg, tmp_path):
    reg.save("a", energy(), {"kind": "trained"})
    good = torch.load(reg.export("a", tmp_path / "a.pt"), weights_only=True)
    marker = tmp_path / "executed"
    evil = tmp_path / "evil.pt"
    torch.save({**good, "card": _Payload(marker)}, evil)
    probe = tmp_path / "probe.pt"  # the same payload really runs when unpickled without weights_only
    torch.save(_Payload(tmp_path / "probe-ran"), probe)
    torch.load(probe, weights_only=False)
    assert (tmp_path / "probe-ran").exists()

    fresh = Registry(tmp_path / "fresh")
    for attempt in (lambda: fresh.import_(evil), lambda: load_any(evil, fresh)):
        with pytest.raises(CsqlError) as err:
            attempt()
        msg = str(err.value)
        assert "refused" in msg and "weights_only=True" in msg and "\n" not in msg
        assert "\x1b" not in msg and "Re-running" not in msg  # torch's coloured advice is cut off
    res = runner.invoke(app, ["registry", "import", str(evil), "--registry", str(fresh.root)])
    assert res.exit_code == 1
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "refused" in lines[0]
    assert not marker.exists()
    assert not fresh.root.exists()  # nothing written


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda b: {k: v for k, v in b.items() if k != "card"}, "missing key(s) card"),
        (lambda b: {**b, "extra": torch.zeros(1)}, "unexpected key(s) extra"),
        (lambda b: {**b, "csql_export": 2}, "format 2, expected 1"),
        (lambda b: {**b, "card": "{nope"}, "card is not valid JSON"),
        (lambda b: {**b, "weights": {"x": 1}}, "'weights' must be a non-empty dict"),
        (lambda b: [1, 2], "holds a list"),
        (lambda b: {**b, "weights": {k: v + 1e-3 for k, v in b["weights"].items()}}, "weights.safetensors is corrupt"),
        (lambda b: {**b, "card": b["card"].replace('"EnergyPolicy"', '"Nope"')}, "unknown policy class 'Nope'"),
    ],
)
def test_a_malformed_or_altered_pt_is_refused_and_nothing_is_written(reg, tmp_path, change, message):
    reg.save("a", energy(), {"kind": "trained"})
    blob = torch.load(reg.export("a", tmp_path / "a.pt"), weights_only=True)
    bad = tmp_path / "bad.pt"
    torch.save(change(blob), bad)
    fresh = Registry(tmp_path / "fresh")
    with pytest.raises(CsqlError, match=message.replace("(", r"\(").replace(")", r"\)")):
        fresh.import_(bad)
    assert not fresh.root.exists()


def test_load_any_takes_a_folder_a_pt_or_a_ref(reg, tmp_path):
    policy = energy()
    entry = reg.save("mw/reach-v3", policy, {"kind": "trained"})
    pt = reg.export("mw/reach-v3", tmp_path / "p.pt")
    for what in (entry.path, str(entry.path), pt, "mw/reach-v3", "mw/reach-v3@1"):
        loaded, card = load_any(what, reg)
        same_behaviour(policy, loaded)
        assert card["name"] == "mw/reach-v3"
    assert load_any("mw/reach-v3", reg.root)[1]["version"] == 1
    with pytest.raises(CsqlError, match="no policy folder at nope, and no entry named 'nope' in the registry"):
        load_any("nope", reg)
    with pytest.raises(CsqlError, match="no .pt file at"):
        load_any(tmp_path / "missing.pt", reg)
    with pytest.raises(CsqlError, match="no policy folder at /no/such"):
        load_any("/no/such", reg)
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(CsqlError, match="not a .pt export"):
        load_any(tmp_path / "x.txt", reg)


# --------------------------------------------------------------------------- CLI
def _cli(*args: str):
    return runner.invoke(app, list(args))


def _one_line_error(res) -> str:
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.stderr
    return lines[0]


def test_cli_list_show_export_import_rm(reg, tmp_path):
    reg.save("mw/reach-v3", energy(0), {"kind": "trained", "task": "mw/reach-v3"})
    reg.save("mw/reach-v3", energy(1), {"kind": "trained", "task": "mw/reach-v3"})
    r = ["--registry", str(reg.root)]
    res = _cli("registry", "list", "--json", *r)
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout)
    assert [row["ref"] for row in rows] == ["mw/reach-v3@1", "mw/reach-v3@2"] and rows[0]["kind"] == "trained"
    assert _cli("registry", "list", *r).exit_code == 0
    res = _cli("registry", "show", "mw/reach-v3", "--json", *r)
    assert res.exit_code == 0 and json.loads(res.stdout)["version"] == 2
    assert "mw/reach-v3@1" in _cli("registry", "show", "mw/reach-v3@1", *r).stdout
    pt = tmp_path / "e.pt"
    assert _cli("registry", "export", "mw/reach-v3@1", "-o", str(pt), *r).exit_code == 0 and pt.is_file()
    res = _cli("registry", "import", str(pt), "--name", "copied", *r)
    assert res.exit_code == 0 and "copied@1" in res.stdout
    refused = _one_line_error(_cli("registry", "rm", "mw/reach-v3", *r))
    assert "refusing to remove 'mw/reach-v3' without a version" in refused
    assert _cli("registry", "rm", "mw/reach-v3@1", *r).exit_code == 0
    assert reg.versions("mw/reach-v3") == [2]
    assert "no entry named 'ghost'" in _one_line_error(_cli("registry", "show", "ghost", *r))


def test_cli_verify_exits_non_zero_on_a_corrupted_entry(reg):
    reg.save("a", energy(0), {"kind": "trained"})
    bad = reg.save("b", energy(1), {"kind": "trained"})
    r = ["--registry", str(reg.root)]
    assert _cli("registry", "verify", "a", *r).exit_code == 0
    flip_byte(bad.path / WEIGHTS_FILE)
    res = _cli("registry", "verify", *r)
    assert "1 of 2 entries failed verification" in _one_line_error(res)
    assert "ok    a@1" in res.stdout and "FAIL  b@1" in res.stdout and "corrupt" in res.stdout
    assert _cli("registry", "verify", "b@1", *r).exit_code == 1


def test_cli_train_writes_a_registry_entry_and_eval_takes_a_ref(tmp_path, monkeypatch):
    monkeypatch.setenv("CSQL_REGISTRY", str(tmp_path / "reg"))
    tiny = ["--steps", "60", "--eval-every", "0", "--eval-episodes", "1", "--quiet", *[f"--set={s}" for s in TINY_SQL]]
    for _ in range(2):
        res = _cli("train", "--task", "multigoal", "--name", "mg/tiny", *tiny)
        assert res.exit_code == 0, res.output
    assert "saved mg/tiny@2" in res.stdout
    reg = Registry()
    assert reg.versions("mg/tiny") == [1, 2]
    card = reg.show("mg/tiny")
    assert card["kind"] == "trained" and card["task"] == "multigoal" and card["train_steps"] == 60
    res = _cli("eval", "mg/tiny@1", "--task", "multigoal", "--episodes", "2", "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["policy"] == "mg/tiny@1"
    other = tmp_path / "other"
    res = _cli("train", "--task", "multigoal", "--registry", str(other), *tiny)
    assert res.exit_code == 0 and Registry(other).versions("multigoal") == [1]
    assert "--name and --registry make a registry entry" in _one_line_error(
        _cli("train", "--out", str(tmp_path / "f"), "--name", "x", *tiny))
    assert "invalid entry name" in _one_line_error(_cli("train", "--name", "a@b", *tiny))
    assert "no entry named 'ghost'" in _one_line_error(_cli("eval", "ghost", "--episodes", "1"))


# --------------------------------------------------------------------------- golden
def test_golden_entry_keeps_loading_and_acting_the_same():
    """A committed tiny entry (tests/golden/README.md): a format break fails here."""
    expected = json.loads((GOLDEN / "expected_actions.json").read_text())
    reg = Registry(GOLDEN / "registry")
    assert reg.verify() == [(expected["ref"], True, "ok")]
    policy, card = reg.load("golden-multigoal")
    assert (card["name"], card["version"], card["kind"]) == ("golden-multigoal", 1, "trained")
    assert card["task"] == "multigoal" and card["registry_schema"] == 1
    assert card["command"].startswith("csql train --task multigoal") and "--name golden-multigoal" in card["command"]
    obs = torch.tensor(expected["observations"])
    xi = torch.tensor(expected["noise"])
    with torch.no_grad():
        actions = policy.sampler(obs, xi)
        q = policy.q_value(obs, actions)
    torch.testing.assert_close(actions, torch.tensor(expected["actions"]), rtol=0, atol=1e-5)
    torch.testing.assert_close(q, torch.tensor(expected["q_values"]), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(policy.act(obs.numpy(), deterministic=True), expected["deterministic_actions"],
                               atol=1e-5)
    assert load_replay_states(reg.resolve("golden-multigoal")).shape == (300, 2)


def test_a_card_never_makes_load_import_a_module_outside_composable_sql(reg, tmp_path, monkeypatch):
    entry = reg.save("a", energy(), {"kind": "trained"})
    assert reg.show("a")["policy_module"] == "composable_sql.models.energy_policy"
    (tmp_path / "csql_marker_mod.py").write_text(f"open({str(tmp_path / 'imported')!r}, 'w')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    card = json.loads((entry.path / "card.json").read_text())
    card.update(policy_class="Nope", policy_module="csql_marker_mod")
    (entry.path / "card.json").write_text(json.dumps(card))
    with pytest.raises(CsqlError, match="unknown policy class 'Nope'"):
        reg.load("a")
    assert not (tmp_path / "imported").exists()


def test_a_transition_sample_travels_with_the_entry_and_its_pt(reg, tmp_path):
    from composable_sql.storage.policy_folder import TRANSITIONS_FILE, load_replay_transitions

    rng = np.random.default_rng(0)
    trans = {"obs": states(30), "act": states(30, seed=1), "next_obs": states(30, seed=2),
             "terminated": (rng.random(30) < 0.1).astype(np.float32)}
    entry = reg.save("a", energy(), {"kind": "trained"}, states(), trans)
    assert TRANSITIONS_FILE in reg.show("a")["files"]
    blob = torch.load(reg.export("a", tmp_path / "a.pt"), weights_only=True)
    assert set(blob["replay_transitions"]) == set(trans)
    copy = reg.import_(tmp_path / "a.pt", name="b")
    for path in (entry.path, copy.path):
        got = load_replay_transitions(path)
        for k, v in trans.items():
            np.testing.assert_array_equal(got[k], v)
    flip_byte(entry.path / TRANSITIONS_FILE)
    assert "replay_transitions.safetensors is corrupt" in reg.verify("a@1")[0][2]


def test_a_pt_whose_replay_states_do_not_fit_the_policy_is_refused_on_import(reg, tmp_path):
    """The shape checks of a folder's payloads apply to a .pt export too (the hash alone does not make it fit)."""
    import hashlib

    from composable_sql.storage.pt_file import safetensors_bytes

    policy = EnergyPolicy(2, 2, (8,), 1.0, 0.9)
    reg.save("ok", policy, {"kind": "trained", "task": "x"}, states(10, 2))
    pt = reg.export("ok", tmp_path / "ok.pt")
    blob = torch.load(pt, weights_only=True)
    blob["replay_states"] = torch.zeros(4, 3)
    card = json.loads(blob["card"])
    card["files"][STATES_FILE] = hashlib.sha256(safetensors_bytes({"obs": blob["replay_states"]})).hexdigest()
    blob["card"] = json.dumps(card)
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(CsqlError, match=r"holds states of shape \[4, 3\], not \[N, 2\]"):
        reg.import_(tmp_path / "bad.pt", name="bad")
    assert reg.versions("bad") == []
