import json

import numpy as np
import pytest
import torch

from composable_sql.errors import CsqlError
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.storage.policy_folder import (
    CARD_FILE,
    STATES_FILE,
    WEIGHTS_FILE,
    load_policy,
    load_replay_states,
    save_policy,
    verify_policy,
)


def make_policy(seed=0):
    torch.manual_seed(seed)
    return EnergyPolicy(3, 2, (16, 16), alpha=0.5, gamma=0.95)


def test_save_load_gives_identical_actions_for_the_same_noise(tmp_path):
    pol = make_policy()
    states = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    path = save_policy(tmp_path / "p", pol, {"kind": "trained", "task": "x"}, replay_states=states)
    loaded, card = load_policy(path)
    obs = np.random.default_rng(1).normal(size=(5, 3)).astype(np.float32)
    a1 = pol.act(obs, torch.Generator().manual_seed(7))
    a2 = loaded.act(obs, torch.Generator().manual_seed(7))
    np.testing.assert_array_equal(a1, a2)
    assert card["kind"] == "trained" and card["policy_spec"]["alpha"] == 0.5
    assert set(card["files"]) == {WEIGHTS_FILE, STATES_FILE}
    np.testing.assert_array_equal(load_replay_states(path), states)


def test_flipped_byte_in_weights_is_caught_by_verify_and_load(tmp_path):
    path = save_policy(tmp_path / "p", make_policy(), {"kind": "trained"})
    w = path / WEIGHTS_FILE
    data = bytearray(w.read_bytes())
    data[len(data) // 2] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(CsqlError, match="corrupt"):
        verify_policy(path)
    with pytest.raises(CsqlError, match="corrupt"):
        load_policy(path)


def test_truncated_weights_and_broken_card_are_clear_errors(tmp_path):
    path = save_policy(tmp_path / "p", make_policy(), {"kind": "trained"})
    w = path / WEIGHTS_FILE
    w.write_bytes(w.read_bytes()[:50])
    with pytest.raises(CsqlError, match="corrupt"):
        load_policy(path)
    path2 = save_policy(tmp_path / "q", make_policy(), {"kind": "trained"})
    (path2 / CARD_FILE).write_text("{not json")
    with pytest.raises(CsqlError, match="not valid JSON"):
        load_policy(path2)
    with pytest.raises(CsqlError, match="no policy folder"):
        load_policy(tmp_path / "missing")


def test_weights_that_do_not_match_the_card_spec_are_refused(tmp_path):
    path = save_policy(tmp_path / "p", make_policy(), {"kind": "trained"})
    card = json.loads((path / CARD_FILE).read_text())
    card["policy_spec"]["hidden"] = [8, 8]
    (path / CARD_FILE).write_text(json.dumps(card))
    with pytest.raises(CsqlError, match="do not match"):
        load_policy(path)


def test_existing_folder_is_not_overwritten_without_asking(tmp_path):
    path = save_policy(tmp_path / "p", make_policy(0), {"kind": "trained", "tag": "first"})
    with pytest.raises(CsqlError, match="already exists"):
        save_policy(path, make_policy(1), {"kind": "trained", "tag": "second"})
    assert json.loads((path / CARD_FILE).read_text())["tag"] == "first"
    save_policy(path, make_policy(1), {"kind": "trained", "tag": "second"}, overwrite=True)
    assert json.loads((path / CARD_FILE).read_text())["tag"] == "second"
    assert [p.name for p in tmp_path.iterdir()] == ["p"]  # no temp folders left behind


def test_nan_weights_are_never_written_and_json_output_is_strict(tmp_path):
    from composable_sql.storage.policy_folder import strict_json

    policy = EnergyPolicy(2, 2, (8,), 1.0, 0.9)
    with torch.no_grad():
        next(policy.parameters())[0, 0] = float("nan")
    with pytest.raises(CsqlError, match=r"holds NaN weights \(q\.net\.state_in\.weight\); nothing was written"):
        save_policy(tmp_path / "p", policy, {"kind": "trained"})
    assert not (tmp_path / "p").exists() and list(tmp_path.iterdir()) == []
    text = strict_json({"a": float("nan"), "b": [1.0, float("inf")], "c": np.float32(2.5), "d": (1, 2)})
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": 2.5, "d": [1, 2]}


@pytest.mark.parametrize("payload, message", [
    ("states-garbage", "replay_states.safetensors is not a readable tensor file"),
    ("states-1d", "holds states of shape [10], not [N, 3]"),
    ("states-wrong-dim", "holds states of shape [10, 4], not [N, 3]"),
    ("states-wrong-key", "holds ['x'], expected ['obs']"),
    ("transitions-short-act", "has inconsistent shapes"),
])
def test_replay_payloads_with_valid_hashes_but_bad_content_fail_verify_in_one_line(tmp_path, payload, message):
    """A hand-made payload whose sha256 was written into the card still has to be a sample of this policy."""
    from safetensors.torch import save_file

    from composable_sql.storage.policy_folder import TRANSITIONS_FILE, sha256_file

    rng = np.random.default_rng(0)
    trans = {"obs": rng.normal(size=(10, 3)), "act": rng.normal(size=(10, 2)), "next_obs": rng.normal(size=(10, 3)),
             "terminated": np.zeros(10)}
    path = save_policy(tmp_path / "p", make_policy(), {"kind": "trained"},
                       replay_states=rng.normal(size=(10, 3)).astype(np.float32), transitions=trans)
    verify_policy(path)  # the honest one passes
    kind, what = payload.split("-", 1)
    target = path / (STATES_FILE if kind == "states" else TRANSITIONS_FILE)
    if what == "garbage":
        target.write_bytes(b"\x00garbage")
    elif kind == "states":
        shape = (10, 3) if what == "wrong-key" else (10,) if what == "1d" else (10, 4)
        key, arr = ("x" if what == "wrong-key" else "obs"), np.zeros(shape)
        save_file({key: torch.as_tensor(arr, dtype=torch.float32)}, target)
    else:
        save_file({k: torch.as_tensor(v[:5] if k == "act" else v) for k, v in trans.items()}, target)
    card = json.loads((path / CARD_FILE).read_text())
    card["files"][target.name] = sha256_file(target)
    (path / CARD_FILE).write_text(json.dumps(card))
    with pytest.raises(CsqlError, match=message.replace("[", r"\[").replace("]", r"\]")):
        verify_policy(path)


def test_infinite_weights_are_refused_on_save_and_on_load_but_tabular_tables_may_hold_minus_inf(tmp_path):
    from safetensors.torch import load_file, save_file

    from composable_sql.models.discrete_policies import TabularPolicy
    from composable_sql.storage.policy_folder import sha256_file

    policy = EnergyPolicy(2, 2, (8,), 1.0, 0.9)
    with torch.no_grad():
        next(policy.parameters())[0, 1] = float("-inf")
    with pytest.raises(CsqlError, match=r"holds infinite weights \(q\.net\.state_in\.weight\); nothing was written"):
        save_policy(tmp_path / "p", policy, {"kind": "trained"})
    assert list(tmp_path.iterdir()) == []
    # a weights file edited to hold inf, with its hash updated on the card, loads to a clear error
    path = save_policy(tmp_path / "q", EnergyPolicy(2, 2, (8,), 1.0, 0.9), {"kind": "trained"})
    tensors = load_file(path / WEIGHTS_FILE)
    tensors["q.net.state_in.weight"][0, 0] = float("inf")
    save_file(tensors, path / WEIGHTS_FILE)
    card = json.loads((path / CARD_FILE).read_text())
    card["files"][WEIGHTS_FILE] = sha256_file(path / WEIGHTS_FILE)
    (path / CARD_FILE).write_text(json.dumps(card))
    with pytest.raises(CsqlError, match=r"holds infinite weights \(q\.net\.state_in\.weight\) in .*it cannot act"):
        load_policy(path)
    # -inf in a Q table marks an action never worth taking: saved and loaded as it is; +inf is refused
    table = np.zeros((3, 2))
    table[1, 0] = -np.inf
    loaded, _ = load_policy(save_policy(tmp_path / "t", TabularPolicy(3, 2, 0.5, 0.9, q=table), {"kind": "trained"}))
    assert loaded.q[1, 0].item() == -np.inf
    table[2, 1] = np.inf
    with pytest.raises(CsqlError, match=r"holds infinite weights \(q\)"):
        save_policy(tmp_path / "t2", TabularPolicy(3, 2, 0.5, 0.9, q=table), {"kind": "trained"})


# -- cards written before options were removed (issue 36; config_fields.REMOVED_FIELDS) ----------------------------

GOLDEN_ENTRY = __import__("pathlib").Path(__file__).parent / "golden" / "registry" / "golden-multigoal" / "1"
OLD_SQL_LEARNER = {
    "alpha": 0.5, "gamma": 0.95, "hidden": [16, 16], "value_proposal": "uniform", "bandwidth_floor": 0.001,
    "squash_correction": True, "grad_clip": 0.0, "twin_q": False, "alpha_final": 0.0, "alpha_anneal_steps": 0,
    "alpha_anneal_start": 0, "alpha_target_spread": 0.0, "alpha_lr": 0.0003, "n_step_correction": "none",
    "flat_weight": 0.0, "flat_actions": 16,
}
"""A soft-Q card's learner config as csql wrote it before the removal: every removed field at its default."""


def _old_card(algo: str = "sql", **learner) -> dict:
    return {"kind": "trained", "algo": algo, "task": "x",
            "config": {"learner": {**OLD_SQL_LEARNER, **learner}, "train": {"steps": 10, "seed": 0}}}


def test_a_card_naming_removed_fields_at_their_defaults_loads_and_acts_as_saved(tmp_path):
    pol = make_policy()
    path = save_policy(tmp_path / "p", pol, _old_card())
    loaded, card = load_policy(path)
    assert card["config"]["learner"]["twin_q"] is False  # the card itself is read as written
    obs = np.random.default_rng(1).normal(size=(4, 3)).astype(np.float32)
    np.testing.assert_array_equal(pol.act(obs, torch.Generator().manual_seed(3)),
                                  loaded.act(obs, torch.Generator().manual_seed(3)))
    # the removed fields are the algo's: another algo's field of the same name is not checked
    save_policy(tmp_path / "dqn", make_policy(), {**_old_card("soft-dqn"), "config": {"learner": {
        "fourier": 4, "grad_clip": 10.0}}})
    load_policy(tmp_path / "dqn")
    save_policy(tmp_path / "ddpg", make_policy(), _old_card("ddpg", twin_q=True, grad_clip=5.0))
    load_policy(tmp_path / "ddpg")


@pytest.mark.parametrize("algo, field, value, shown", [
    ("sql", "twin_q", True, "twin_q=True"),
    ("sql", "value_proposal", "sampler", "value_proposal='sampler'"),
    ("sql", "flat_weight", 1.0, "flat_weight=1.0"),
    ("sql", "squash_correction", 1, "squash_correction=1"),  # true is not 1
    ("soft-dqn", "fourier", 2, "fourier=2"),
])
def test_a_card_naming_a_removed_field_at_another_value_is_refused_in_one_line(tmp_path, algo, field, value, shown):
    from composable_sql.storage.pt_file import export_pt, policy_from_pt

    good = save_policy(tmp_path / "good", make_policy(), _old_card(algo))
    pt = export_pt(good, tmp_path / "p.pt")
    path = save_policy(tmp_path / "p", make_policy(), _old_card(algo, **{field: value}))
    want = f"card config field {shown} is no longer supported (removed in issue 36); retrain"
    with pytest.raises(CsqlError) as err:
        load_policy(path)
    assert str(err.value) == f"{path}: {want}"
    blob = torch.load(pt, weights_only=True)  # the same card inside a .pt export
    blob["card"] = json.dumps({**json.loads(blob["card"]), "config": _old_card(algo, **{field: value})["config"]})
    torch.save(blob, pt)
    with pytest.raises(CsqlError, match=f"{pt}: {want}".replace("(", r"\(").replace(")", r"\)")):
        policy_from_pt(pt)


def test_eval_and_finetune_take_the_golden_card_and_refuse_it_with_a_removed_option_on(tmp_path):
    """The golden entry's card (written before the removal) names value_proposal, bandwidth_floor,
    squash_correction and grad_clip at their defaults: it evaluates and is a fine-tuning init. With twin_q=true on
    its card both commands stop with one line naming the field."""
    import shutil

    from typer.testing import CliRunner

    from composable_sql.cli.main import app
    from composable_sql.training.finetune import plan_finetune

    golden = json.loads((GOLDEN_ENTRY / CARD_FILE).read_text())["config"]["learner"]
    assert {"value_proposal", "bandwidth_floor", "squash_correction", "grad_clip"} <= set(golden)
    plan = plan_finetune(str(GOLDEN_ENTRY), "multigoal", steps=300)
    assert not hasattr(plan.cfg, "value_proposal") and plan.cfg.hidden == (16, 16)
    runner = CliRunner()
    res = runner.invoke(app, ["eval", str(GOLDEN_ENTRY), "--task", "multigoal", "--episodes", "1", "--json"])
    assert res.exit_code == 0, res.output

    twin = tmp_path / "twin"
    shutil.copytree(GOLDEN_ENTRY, twin)  # the card holds the payload hashes and is not hashed itself
    card = json.loads((twin / CARD_FILE).read_text())
    card["config"]["learner"]["twin_q"] = True
    (twin / CARD_FILE).write_text(json.dumps(card))
    want = f"error: {twin}: card config field twin_q=True is no longer supported (removed in issue 36); retrain"
    for args in (["eval", str(twin), "--task", "multigoal", "--episodes", "1"],
                 ["finetune", "--init", str(twin), "--task", "multigoal", "--steps", "300",
                  "--registry", str(tmp_path / "reg")]):
        res = runner.invoke(app, args)
        assert res.exit_code == 1, res.output
        assert [ln for ln in res.stderr.splitlines() if ln.strip()] == [want]
