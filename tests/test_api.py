"""The curated top-level API: every name resolves to its subpackage's object, and importing the package is cheap."""

from __future__ import annotations

import subprocess
import sys

import pytest

import composable_sql


@pytest.mark.parametrize("name", sorted(composable_sql._EXPORTS))
def test_a_curated_name_is_the_object_of_its_module(name):
    import importlib

    assert getattr(composable_sql, name) is getattr(importlib.import_module(composable_sql._EXPORTS[name]), name)
    assert name in dir(composable_sql) and name in composable_sql.__all__


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'train'"):
        composable_sql.train  # noqa: B018


def test_importing_the_package_or_its_errors_loads_neither_torch_nor_a_simulator():
    code = ("import sys, composable_sql, composable_sql.errors; "
            "print(sorted(m for m in ('torch', 'mujoco', 'robosuite', 'metaworld', 'ray') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_readme_names_are_enough_for_the_main_job():
    """The README's library example, on a tiny budget: train, evaluate, save, load, through the curated names."""
    from composable_sql import Registry, get_task, load_any, make_env, rollout, summarize, train_on_task, trained_card

    out = train_on_task("multigoal", "sql", 60, 0, None, ["hidden=8,8", "batch_size=16", "kernel_particles=4",
                                                          "value_particles=4", "state_sample=8"],
                        {"eval_every": 0, "learning_starts": 20})
    spec, env = get_task("multigoal"), make_env("multigoal")
    assert set(summarize(rollout(out.policy, env, 2, seed=0), spec.metrics)) >= {"mean_return", "success_rate"}
    import tempfile

    with tempfile.TemporaryDirectory() as root:
        reg = Registry(root)
        entry = reg.save("multigoal", out.policy, trained_card(spec, env, out, "sql", "test"), out.replay_states,
                         out.replay_transitions)
        policy, card = load_any(entry.ref, reg)
        assert card["task"] == "multigoal" and type(policy) is type(out.policy)


def test_csql_help_loads_neither_torch_nor_a_simulator():
    """The CLI's commands import the library when they run (cli/__init__.py), so the help answers without it."""
    code = ("import sys; sys.argv = ['csql', '--help']\nimport composable_sql.cli.main as m\ntry:\n    m.main()\n"
            "except SystemExit:\n    pass\n"
            "print(sorted(x for x in ('torch', 'mujoco', 'robosuite', 'metaworld', 'ray') if x in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
