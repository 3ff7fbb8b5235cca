import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from composable_sql.cli.main import app
from tests.helpers import TINY_SQL

runner = CliRunner()
TINY = [f"--set={s}" for s in TINY_SQL]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "mg"
    res = runner.invoke(
        app, ["train", "--task", "multigoal", "--steps", "120", "--seed", "0", "--out", str(out),
              "--eval-every", "60", "--eval-episodes", "2", "--quiet", *TINY],
    )
    assert res.exit_code == 0, res.output
    return out


def test_train_writes_a_policy_folder_with_card(trained):
    card = json.loads((trained / "card.json").read_text())
    assert card["task"] == "multigoal" and card["algo"] == "sql" and card["kind"] == "trained"
    assert card["alpha"] == 10.0 and card["config"]["learner"]["hidden"] == [32, 32]
    assert [row["step"] for row in card["curve"]] == [60, 120]


def test_eval_json_has_the_promised_keys(trained):
    res = runner.invoke(app, ["eval", str(trained), "--task", "multigoal", "--episodes", "5", "--json"])
    assert res.exit_code == 0, res.output
    m = json.loads(res.stdout)
    for key in ("episodes", "mean_return", "success_rate", "goals_reached", "goal_counts"):
        assert key in m
    assert m["episodes"] == 5 and sum(m["goal_counts"].values()) == round(m["success_rate"] * 5), m


def test_plot_writes_a_png(trained, tmp_path):
    out = tmp_path / "fig.png"
    res = runner.invoke(app, ["plot", str(trained), "--task", "multigoal", "-o", str(out), "--episodes", "5"])
    assert res.exit_code == 0, res.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out2 = tmp_path / "keep.png"
    out2.write_bytes(b"mine")
    res = runner.invoke(app, ["plot", str(trained), "--task", "multigoal", "-o", str(out2), "--episodes", "5"])
    assert res.exit_code == 1 and "already exists; choose another -o or pass --overwrite" in res.output
    assert out2.read_bytes() == b"mine"  # nothing stored is damaged
    res = runner.invoke(app, ["plot", str(trained), "--task", "multigoal", "-o", str(out2), "--episodes", "5",
                              "--overwrite"])
    assert res.exit_code == 0, res.output
    assert out2.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("cmd", [[], ["train"], ["eval"], ["plot"], ["tasks"], ["config"]])
def test_help_works_for_every_command(cmd):
    res = runner.invoke(app, [*cmd, "--help"])
    assert res.exit_code == 0 and "Usage" in res.output


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "--task", "nope"], "unknown task 'nope'; known tasks:"),
        (["train", "--steps", "-5"], "--steps must be a positive"),
        (["train", "--alpha", "0"], "--alpha must be > 0"),
        (["train", "--alpha", "-1"], "--alpha must be > 0"),
        (["train", "--algo", "ppo"], "unknown algo 'ppo'"),
        (["train", "--set", "bogus=1"], "--set bogus: unknown field"),
        (["train", "--set", "batch_size=abc"], "expected int"),
        (["train", "--device", "cuda:7"], "--device cuda"),
        (["eval", "/no/such/policy"], "no policy folder at /no/such/policy"),
        (["plot", "/no/such/policy"], "no policy folder"),
        (["train", "--resume", "/no/such.pt"], "no checkpoint at /no/such.pt"),
        (["train", "--checkpoint-every", "100"], "--checkpoint-every needs --checkpoint"),
        (["train", "--checkpoint", "/"], "--checkpoint / is a folder"),
        (["train", "--checkpoint", "/proc/ck.pt"], "--checkpoint /proc/ck.pt: cannot write to /proc/"),
        (["eval", "multigoal", "--registry", "/no/such/root"], "--registry /no/such/root is not a folder"),
        (["train", "--seed", "-1"], "--seed must be between 0 and 4294967295 (got -1)"),
        (["train", "--seed", "99999999999999999999"], "--seed must be between 0 and"),
        (["eval", "multigoal", "--seed", "-1"], "--seed must be between 0 and"),
        (["plot", "multigoal", "--seed", "-1"], "--seed must be between 0 and"),
        (["compose", "a", "b", "--seed", "-1"], "--seed must be between 0 and"),
        (["compose", "a", "b", "--weights", ""], "--weights is empty"),
        (["train", "--threads", "100000"], "--threads must be between 0"),
        (["train", "--threads", "-1"], "--threads must be between 0"),
        (["train", "--device", "mps"], "unsupported device 'mps'"),
        (["train", "--alpha", "2", "--set", "alpha=3"], "give the temperature once"),
        (["train", "--name", ""], "--name must not be empty"),
        (["train", "--out", "/proc/x"], "--out /proc/x: cannot write to /proc/"),
        (["train", "--registry", "/proc/reg"], "--registry /proc/reg: cannot write to /proc/"),
        (["train", "--registry", "/etc/hostname"], "--registry /etc/hostname is a file, not a registry folder"),
        (["train", "--out", "/etc/hostname/x"], "/etc/hostname is a file, not a folder"),
        (["plot", "multigoal", "-o", "/proc/x.png"], "-o /proc/x.png: cannot write to /proc/"),
        (["train", "--eval-episodes", "-2"], "--eval-episodes must be >= 1 (got -2)"),
        (["train", "--set", "hidden=abc"], "expected comma-separated int values, e.g. hidden=256,256"),
        (["train", "--set", "bogus=1"], "loop fields: checkpoint_every, eval_episodes"),
        (["train", "--set", "=3"], "--set expects key=value, got '=3'"),
        (["train", "--set", "steps=5"], "--set steps: give it as --steps N, its own flag"),
        (["train", "--set", "seed=5"], "--set seed: give it as --seed N, its own flag"),
        (["registry", "verify", "--registry", "/no/such/root"], "--registry /no/such/root is not a folder"),
        (["registry", "show", "x", "--registry", "/no/such/root"], "--registry /no/such/root is not a folder"),
        (["eval", "multigoal@0"], "invalid version in 'multigoal@0'"),
        (["eval", "multigoal@abc"], "invalid version in 'multigoal@abc'"),
        (["config", "--algo", "sql", "--task", "maze-two-routes"], "algo 'sql' is for continuous actions"),
        (["registry", "list", "--registry", "/etc/hostname"], "--registry /etc/hostname is a file"),
        (["finetune", "--init", "x", "--task", "multigoal", "--seed", "99999999999999999999"], "--seed must be"),
        (["finetune", "--init", "x", "--task", "multigoal", "--name", ""], "--name must not be empty"),
        (["finetune", "--init", "x", "--task", "multigoal", "--registry", "/proc/reg"], "--registry /proc/reg: cannot"),
        (["compose", "a", "b", "--registry", "/proc/reg"], "--registry /proc/reg: cannot write to /proc/"),
        (["registry", "import", "/etc/hostname", "--registry", "/proc/reg"], "--registry /proc/reg: cannot write"),
        (["eval", "x", "--task", "point-reach-left", "--maze", "/etc/hostname"], "give --task or --maze, not both"),
        (["train", "--task", "multigoal", "--maze", "/etc/hostname"], "give --task or --maze, not both"),
        (["solve", "--task", "maze-two-routes", "--maze", "/etc/hostname"], "give --task or --maze, not both"),
        (["eval", "foo@1.pt"], "no .pt file at foo@1.pt"),
        (["train", "--eval-episodes", "0"], "--eval-episodes must be >= 1"),
        (["train", "--set", "batch_size=0"], "config batch_size=0: must be >= 1"),
        (["train", "--set", "gamma=1.5"], "config gamma=1.5: must be in [0, 1)"),
        (["train", "--set", "kernel_particles=1"], "config kernel_particles=1: must be >= 2"),
        (["train", "--set", "value_particles=0"], "config value_particles=0"),
        (["train", "--set", "target_update_interval=0"], "config target_update_interval=0"),
        (["train", "--set", "value_proposal=sampler"], "--set value_proposal: this option was removed"),
        (["train", "--set", "kernel_update_ratio=2"], "config kernel_update_ratio=2.0"),
        (["train", "--set", "hidden=-3"], "config hidden=(-3,)"),
        (["train", "--set", "alpha=inf"], "config alpha=inf: must be finite"),
        (["train", "--set", "warmup_steps=-1"], "config warmup_steps=-1: must be >= 0"),
    ],
)
def test_bad_arguments_give_one_line_error_and_nonzero_exit(args, message):
    res = runner.invoke(app, args)
    assert res.exit_code != 0
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.stderr
    assert message in lines[0]


@pytest.mark.parametrize("args", [
    ["train", "--task", "[/x]"],
    ["rollout", str(Path(__file__).parent / "golden" / "registry" / "golden-multigoal" / "1"), "--task", "[/x]"],
    ["eval", "/no/such/[/x]/policy"],
])
def test_user_text_that_looks_like_rich_markup_is_printed_as_it_is(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.stderr
    assert "'[/x]'" in lines[0] or "/no/such/[/x]/policy" in lines[0]
    assert "MarkupError" not in res.stderr


def test_eval_refuses_a_policy_of_other_spaces(trained):
    res = runner.invoke(app, ["eval", str(trained), "--task", "maze-two-routes"])
    assert res.exit_code == 1 and "does not fit this task" in res.stderr, res.stderr


@pytest.mark.parametrize("field, value, message", [
    ("observation_space", {"type": "Box", "shape": [3], "low": [-1] * 3, "high": [1] * 3, "dtype": "float32"},
     "the card's observation space has 3 dimensions but the networks take 2"),
    ("alpha", -5.0, "the card's alpha -5.0 is not a temperature"),
    ("alpha", "hot", "the card's alpha 'hot' is not a temperature"),
    ("action", "discrete", "the card says 'discrete' actions but its policy acts on continuous ones"),
    ("kind", "weird", "the card's kind 'weird' is not one of trained"),
    ("policy_spec", {"alpha": -1.0}, "the card's policy_spec alpha -1.0 is not a temperature"),
])
def test_a_card_edited_against_its_networks_is_refused(trained, tmp_path, field, value, message):
    """The card is not hashed (it holds the hashes): what commands read from it is checked against the policy."""
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(trained, bad)
    card = json.loads((bad / "card.json").read_text())
    card[field] = {**card[field], **value} if field == "policy_spec" else value
    (bad / "card.json").write_text(json.dumps(card))
    for cmd in (["eval", str(bad), "--task", "multigoal", "--episodes", "1"], ["eval", str(bad), "--episodes", "1"]):
        res = runner.invoke(app, cmd)
        assert res.exit_code == 1 and message in res.stderr, res.stderr


def test_a_registry_root_from_the_environment_that_is_a_file_is_named(monkeypatch, tmp_path):
    monkeypatch.setenv("CSQL_REGISTRY", "/etc/hostname")
    for cmd in (["registry", "list"], ["registry", "show", "x"], ["train", "--steps", "10"]):
        res = runner.invoke(app, cmd)
        assert res.exit_code == 1 and "$CSQL_REGISTRY /etc/hostname is a file" in res.stderr, (cmd, res.stderr)


def test_a_card_whose_space_is_not_a_description_is_refused(trained, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(trained, bad)
    card = json.loads((bad / "card.json").read_text())
    card["action_space"] = "Box"
    (bad / "card.json").write_text(json.dumps(card))
    res = runner.invoke(app, ["eval", str(bad), "--episodes", "1"])
    assert res.exit_code == 1 and "the card's action space 'Box' is not a space description" in res.stderr


def test_train_refuses_to_overwrite_an_existing_folder(trained):
    before = (trained / "card.json").read_text()
    res = runner.invoke(app, ["train", "--steps", "10", "--out", str(trained), *TINY])
    assert res.exit_code == 1 and "already exists" in res.stderr
    assert (trained / "card.json").read_text() == before


def test_loop_fields_can_be_set_and_short_runs_warn(tmp_path):
    out = tmp_path / "short"
    res = runner.invoke(app, ["train", "--steps", "40", "--out", str(out), "--quiet", "--eval-episodes", "1", *TINY])
    assert res.exit_code == 0 and "warning: --steps 40 <= learning_starts 1000" in res.stderr
    out2 = tmp_path / "short2"
    res = runner.invoke(app, ["train", "--steps", "40", "--out", str(out2), "--quiet", "--eval-episodes", "1",
                              "--set", "learning_starts=20", "--set", "warmup_steps=20", *TINY])
    assert res.exit_code == 0 and "warning" not in res.stderr
    card = json.loads((out2 / "card.json").read_text())
    assert card["config"]["train"]["learning_starts"] == 20 and card["config"]["train"]["warmup_steps"] == 20


def test_maze_option_loads_a_users_maze_file(tmp_path):
    maze = tmp_path / "corridor.txt"
    maze.write_text("#####\n#S.G#\n#####\n")
    res = runner.invoke(app, ["solve", "--maze", str(maze)])
    assert res.exit_code == 0, res.output
    assert "right 0.99" in res.stdout  # the soft-optimal first move in a corridor to the right
    out = tmp_path / "pol"
    res = runner.invoke(app, ["train", "--maze", str(maze), "--algo", "soft-q", "--steps", "300", "--out", str(out),
                              "--quiet"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["eval", str(out), "--maze", str(maze), "--episodes", "3", "--json"])
    assert res.exit_code == 0, res.output
    m = json.loads(res.stdout)
    assert m["episodes"] == 3 and m["success_rate"] == 1.0 and m["mean_length"] == 2.0, m  # the 2-step path
    res = runner.invoke(app, ["solve", "--maze", str(tmp_path / "missing.txt")])
    assert res.exit_code == 1 and res.stderr.strip() == f"error: no maze file at {tmp_path / 'missing.txt'}"


def test_eval_plot_rollout_take_a_registry_root(tmp_path):
    """A name is looked up in --registry, not in $CSQL_REGISTRY; a missing root is one clear error."""
    reg = tmp_path / "reg"
    res = runner.invoke(app, ["train", "--task", "multigoal", "--steps", "60", "--registry", str(reg), "--name",
                              "mg-here", "--eval-every", "0", "--quiet", *TINY])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["eval", "mg-here", "--task", "multigoal", "--episodes", "2", "--json"])
    assert res.exit_code == 1 and "no entry named 'mg-here'" in res.output  # not in the default registry
    res = runner.invoke(app, ["eval", "mg-here@1", "--task", "multigoal", "--episodes", "2", "--json",
                              "--registry", str(reg)])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["episodes"] == 2
    out = tmp_path / "fig.png"
    res = runner.invoke(app, ["plot", "mg-here", "--task", "multigoal", "-o", str(out), "--episodes", "2",
                              "--registry", str(reg)])
    assert res.exit_code == 0 and out.is_file(), res.output
    rrd = tmp_path / "mg.rrd"
    res = runner.invoke(app, ["rollout", "mg-here", "--task", "multigoal", "--rrd", str(rrd), "--registry", str(reg)])
    assert res.exit_code == 0 and rrd.is_file(), res.output
    res = runner.invoke(app, ["eval", "mg-here", "--task", "multigoal", "--registry", str(tmp_path / "nope")])
    assert res.exit_code == 1 and "is not a folder" in res.output


def test_the_cards_task_default_explains_a_maze_file_that_is_not_here():
    from composable_sql.cli.common import card_task
    from composable_sql.errors import CsqlError

    assert card_task({"task": "multigoal"}, "p") == "multigoal"
    with pytest.raises(CsqlError, match="names a maze file that is not at that path from here; give --task"):
        card_task({"task": "maze:no/such/maze.txt"}, "p")
    with pytest.raises(CsqlError, match="its card names no task"):
        card_task({}, "p")


def _tree(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_overwrite_replaces_policy_folders_only_and_never_a_registry_entry(tmp_path, trained):
    """--overwrite on a folder that is not a policy folder, the current folder, or a path inside a registry is
    refused before any training, and what is there is untouched."""
    notes = tmp_path / "thesis"
    notes.mkdir()
    (notes / "thesis.tex").write_text("years of work")
    reg = tmp_path / "reg"
    res = runner.invoke(app, ["train", "--task", "multigoal", "--steps", "60", "--registry", str(reg),
                              "--eval-every", "0", "--quiet", *TINY])
    assert res.exit_code == 0, res.output
    before = _tree(reg)
    cases = [
        (["train", "--out", str(notes), "--overwrite"], "is a folder but not a policy folder (no card.json)"),
        (["solve", "-o", str(notes), "--overwrite"], "is a folder but not a policy folder (no card.json)"),
        (["train", "--out", str(reg), "--overwrite"], "is a folder but not a policy folder"),
        (["train", "--out", str(reg / "multigoal" / "1"), "--overwrite"], "is inside the registry entries in"),
        (["train", "--out", str(reg / "multigoal" / "9")], "is inside the registry entries in"),
        (["train", "--out", ".", "--overwrite"], "is the current folder or above it"),
        # a file inside a stored entry, a policy folder or the registry root is never written, even with --overwrite
        (["train", "--task", "multigoal", "--checkpoint", str(reg / "multigoal" / "1" / "weights.safetensors"),
          "--overwrite"], "is inside the registry entries in"),
        (["solve", "-o", str(reg / "multigoal" / "1" / "card.json"), "--overwrite"], "is inside the registry entries"),
        (["solve", "-o", str(reg / "solved")], "is inside the registry root"),
        (["train", "--out", str(reg / "newthing")], "is inside the registry root"),
        (["registry", "export", "multigoal@1", "-o", str(reg / "multigoal" / "1" / "x.pt"), "--registry", str(reg)],
         "is inside the registry entries"),
        (["train", "--task", "multigoal", "--checkpoint", str(tmp_path / "p0" / "weights.safetensors"),
          "--overwrite"], "is inside the policy folder"),
    ]
    res = runner.invoke(app, ["train", "--task", "multigoal", "--steps", "60", "--out", str(tmp_path / "p0"),
                              "--eval-every", "0", "--quiet", *TINY])
    assert res.exit_code == 0, res.output
    policy_before = _tree(tmp_path / "p0")
    for args, message in cases:
        res = runner.invoke(app, [*args, "--steps", "60", *TINY] if args[0] == "train" else args)
        assert res.exit_code == 1 and message in res.stderr, (args, res.output)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert (notes / "thesis.tex").read_text() == "years of work" and len(list(notes.iterdir())) == 1
    assert _tree(reg) == before and _tree(tmp_path / "p0") == policy_before
    # a policy folder is still replaced with --overwrite
    res = runner.invoke(app, ["train", "--task", "multigoal", "--steps", "60", "--out", str(tmp_path / "p"),
                              "--eval-every", "0", "--quiet", *TINY])
    res = runner.invoke(app, ["train", "--task", "multigoal", "--steps", "60", "--out", str(tmp_path / "p"),
                              "--overwrite", "--eval-every", "0", "--quiet", *TINY])
    assert res.exit_code == 0, res.output


def test_an_existing_checkpoint_is_replaced_only_when_resumed_or_with_overwrite(tmp_path):
    victim = tmp_path / "victim.pt"
    victim.write_bytes(b"an export someone kept")
    args = ["train", "--task", "multigoal", "--steps", "60", "--out", str(tmp_path / "p"), "--eval-every", "0",
            "--quiet", *TINY, "--checkpoint", str(victim)]
    res = runner.invoke(app, args)
    assert res.exit_code == 1 and f"--checkpoint {victim} already exists" in res.stderr, res.output
    assert victim.read_bytes() == b"an export someone kept" and not (tmp_path / "p").exists()
    ck = tmp_path / "run.ckpt"
    base = ["train", "--task", "multigoal", "--eval-every", "0", "--quiet", *TINY, "--checkpoint", str(ck)]
    assert runner.invoke(app, [*base, "--steps", "60", "--out", str(tmp_path / "a")]).exit_code == 0
    res = runner.invoke(app, [*base, "--steps", "120", "--out", str(tmp_path / "b"), "--resume", str(ck)])
    assert res.exit_code == 0, res.output  # resuming into the same file is the documented way
    res = runner.invoke(app, [*base, "--steps", "60", "--out", str(tmp_path / "c"), "--overwrite"])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("args, message", [
    (["train", "--task", "", "--steps", "60"], "--task must not be empty"),
    (["eval", "x", "--task", " "], "--task must not be empty"),
    (["eval", "x", "--greedy", "100000000"], "--greedy must be between 0 and 4096"),
])
def test_empty_task_and_huge_greedy_are_refused(args, message):
    res = runner.invoke(app, args)
    assert res.exit_code == 1 and res.stderr.startswith(f"error: {message}"), res.output
    assert len(res.stderr.strip().splitlines()) == 1


def test_export_to_a_folder_and_a_name_taken_by_a_file_are_refused_up_front(tmp_path):
    reg = tmp_path / "reg"
    res = runner.invoke(app, ["train", "--task", "multigoal", "--steps", "60", "--registry", str(reg),
                              "--eval-every", "0", "--quiet", *TINY])
    assert res.exit_code == 0, res.output
    (tmp_path / "dd.pt").mkdir()
    res = runner.invoke(app, ["registry", "export", "multigoal@1", "-o", str(tmp_path / "dd.pt"), "--overwrite",
                              "--registry", str(reg)])
    assert res.exit_code == 1 and "is a folder; give a .pt file name" in res.stderr, res.output
    (reg / "stray").write_text("not an entry")
    res = runner.invoke(app, ["train", "--task", "multigoal", "--steps", "60", "--registry", str(reg), "--name",
                              "stray", "--quiet", *TINY])
    assert res.exit_code == 1 and "is a file, so no entry 'stray' can be saved there" in res.stderr, res.output
    assert (reg / "stray").read_text() == "not an entry"


def test_a_last_version_marker_that_is_a_folder_is_refused_before_training_or_importing(tmp_path):
    reg = tmp_path / "reg"
    res = runner.invoke(app, ["train", "--task", "multigoal", "--steps", "60", "--registry", str(reg),
                              "--eval-every", "0", "--quiet", *TINY])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["registry", "export", "multigoal@1", "-o", str(tmp_path / "m.pt"),
                              "--registry", str(reg)])
    assert res.exit_code == 0, res.output
    (reg / "b" / ".last_version").mkdir(parents=True)  # where the registry writes the last version number
    for args in (["train", "--task", "multigoal", "--steps", "60", "--name", "b", "--quiet", *TINY],
                 ["registry", "import", str(tmp_path / "m.pt"), "--name", "b"]):
        res = runner.invoke(app, [*args, "--registry", str(reg)])
        assert res.exit_code == 1 and ".last_version is not a file" in res.stderr, res.output
        assert len(res.stderr.strip().splitlines()) == 1 and "Step" not in res.stderr
    assert sorted(p.name for p in (reg / "b").iterdir()) == [".last_version"]  # nothing was saved next to it


def test_a_run_that_diverges_to_nan_saves_nothing(tmp_path):
    """alpha 1e-320 passes the > 0 check but overflows float32: the NaN policy is refused, not stored as 'ok'."""
    reg = tmp_path / "reg"
    res = runner.invoke(app, ["train", "--task", "multigoal", "--alpha", "1e-320", "--steps", "120", "--registry",
                              str(reg), "--set", "learning_starts=50", "--set", "warmup_steps=50", "--eval-every", "0",
                              "--quiet"])
    assert res.exit_code == 1 and "holds NaN weights" in res.stderr and "nothing was written" in res.stderr, res.output
    assert not (reg / "multigoal").exists()


def test_an_empty_registry_path_is_refused_not_taken_as_the_current_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for cmd in (["registry", "list", "--registry", ""], ["registry", "verify", "--registry", ""],
                ["train", "--steps", "60", "--registry", "", *TINY], ["eval", "multigoal", "--registry", ""]):
        res = runner.invoke(app, cmd)
        assert res.exit_code == 2 and "an empty path; give a folder" in res.output, (cmd, res.output)
    assert list(tmp_path.iterdir()) == []


def test_garbage_to_resume_and_tasks_that_cannot_be_combined_are_one_line_with_no_warning_before(tmp_path):
    garbage = tmp_path / "g.ckpt"
    garbage.write_text("not a checkpoint")
    for cmd, message in (
        (["train", "--steps", "100", "--resume", str(garbage)], "is not a readable csql checkpoint"),
        (["train", "--task", "point-reach-left+reach-left", "--steps", "100"], "cannot be combined"),
    ):
        res = runner.invoke(app, [*cmd, "--out", str(tmp_path / "o"), "--quiet"])
        assert res.exit_code == 1 and message in res.stderr, (cmd, res.output)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr  # no "--steps <= learning_starts" warning first


def test_registry_list_of_a_missing_root_import_with_an_empty_name_and_huge_weights_are_refused(tmp_path, trained):
    res = runner.invoke(app, ["registry", "list", "--registry", str(tmp_path / "typo")])
    assert res.exit_code == 1 and f"--registry {tmp_path / 'typo'} is not a folder" in res.stderr, res.output
    res = runner.invoke(app, ["registry", "import", str(tmp_path / "x.pt"), "--name", "", "--registry",
                              str(tmp_path / "reg")])
    assert res.exit_code == 1 and "--name must not be empty" in res.stderr, res.output
    from composable_sql.composition.qsum import resolve_weights
    from composable_sql.errors import CsqlError

    with pytest.raises(CsqlError, match="weights must be at most 1e"):
        resolve_weights(2, [1e200, 1.0])
    assert resolve_weights(2, [1e6, 1.0]) == [1e6, 1.0]


def test_a_damaged_policy_spec_and_a_damaged_checkpoint_are_one_line_errors(tmp_path, trained):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(trained, bad)
    card = json.loads((bad / "card.json").read_text())
    card["policy_spec"]["alpha"] = "x"
    (bad / "card.json").write_text(json.dumps(card))
    res = runner.invoke(app, ["eval", str(bad), "--episodes", "1"])
    assert res.exit_code == 1, res.output
    assert "the card's policy_spec does not describe a policy of class EnergyPolicy" in res.stderr, res.output
    ck = tmp_path / "run.ckpt"
    base = ["train", "--task", "multigoal", "--eval-every", "0", "--quiet", *TINY]
    res = runner.invoke(app, [*base, "--steps", "60", "--out", str(tmp_path / "a"), "--checkpoint", str(ck)])
    assert res.exit_code == 0, res.output
    import torch

    state = torch.load(ck, weights_only=True)
    loop = state["loop"]
    state["loop"] = "{not json"
    torch.save(state, ck)
    res = runner.invoke(app, [*base, "--steps", "120", "--out", str(tmp_path / "b"), "--resume", str(ck)])
    assert res.exit_code == 1 and f"checkpoint {ck} is damaged (JSONDecodeError" in res.stderr, res.output
    assert res.stderr.strip().splitlines()[-1].startswith("error: checkpoint")  # one line (after the short-run warning)
    state = torch.load(ck, weights_only=True)
    state["loop"], state["replay"]["ptr"] = loop, -5  # plausible-looking, impossible replay pointer
    torch.save(state, ck)
    res = runner.invoke(app, [*base, "--steps", "120", "--out", str(tmp_path / "b"), "--resume", str(ck)])
    assert res.exit_code == 1 and "is damaged (ValueError: replay pointer -5 / size 60" in res.stderr, res.output


def test_a_flattened_name_taken_by_a_file_and_an_empty_out_folder(tmp_path):
    reg = tmp_path / "reg"
    reg.mkdir()
    (reg / "mw__x").write_text("not an entry")  # where the registry keeps the name mw/x
    res = runner.invoke(app, ["train", "--task", "multigoal", "--steps", "60", "--registry", str(reg), "--name",
                              "mw/x", "--quiet", *TINY])
    assert res.exit_code == 1 and "is a file, so no entry 'mw/x' can be saved there" in res.stderr, res.output
    empty = tmp_path / "empty"
    empty.mkdir()  # an empty folder risks nothing: --overwrite fills it
    res = runner.invoke(app, ["train", "--task", "multigoal", "--steps", "60", "--out", str(empty), "--overwrite",
                              "--eval-every", "0", "--quiet", *TINY])
    assert res.exit_code == 0 and (empty / "card.json").is_file(), res.output


def test_registry_json_output_is_strict_json_for_unbounded_spaces(tmp_path):
    import json

    import gymnasium as gym
    import numpy as np

    from composable_sql.models.energy_policy import EnergyPolicy
    from composable_sql.storage.registry import Registry
    from composable_sql.storage.spaces import space_to_json

    unbounded = space_to_json(gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32))
    Registry(tmp_path).save("free", EnergyPolicy(2, 2, (8,), 1.0, 0.9),
                            {"kind": "trained", "task": "free", "observation_space": unbounded})

    def refuse(c):
        raise AssertionError(f"non-standard JSON constant {c}")

    for cmd in (["registry", "show", "free", "--json"], ["registry", "list", "--json"]):
        res = runner.invoke(app, [*cmd, "--registry", str(tmp_path)])
        assert res.exit_code == 0, res.output
        out = json.loads(res.stdout, parse_constant=refuse)
        if cmd[1] == "show":
            assert out["observation_space"]["low"] == [None, None] and out["name"] == "free"


def test_library_errors_name_fields_and_the_cli_shows_the_commands_flags(tmp_path):
    """Below the CLI a CsqlError names the argument or field (``steps must be ...``); the CLI prints the command's
    flag for it (``--steps must be ...``), and the fields the message quotes (`` `name` ``) likewise."""
    import pickle

    from composable_sql.config_fields import set_key, split_set
    from composable_sql.errors import CsqlError
    from composable_sql.training.algos import prepare

    with pytest.raises(CsqlError) as err:
        prepare("multigoal", "sql", 0)
    assert err.value.field == "steps" and str(err.value) == "steps must be a positive number of env steps (got 0)"
    with pytest.raises(CsqlError, match=r"^set bogus: unknown field"):
        prepare("multigoal", "sql", 10, overrides=["bogus=1"])
    with pytest.raises(CsqlError, match=r"^set steps: give it as `steps` N"):
        prepare("multigoal", "sql", 10, overrides=["steps=5"])
    assert str(CsqlError("plain")) == "plain" and CsqlError("plain").field is None
    again = pickle.loads(pickle.dumps(CsqlError("must be >= 1 (got 0)", field="eval_episodes")))
    assert again.field == "eval_episodes" and str(again) == "eval_episodes must be >= 1 (got 0)"
    assert set_key(" n-step = 3") == "n_step" and split_set("hidden = 8,8 ") == ("hidden", "8,8")
    with pytest.raises(CsqlError, match="^set expects key=value"):
        split_set("=3")
    # the CLI: a field the command has a flag for is shown as the flag (a multi-word one too) ...
    res = runner.invoke(app, ["finetune", "--init", "x", "--task", "point-reach-up", "--noise-samples", "4",
                              "--noise-samples-final", "9", "--registry", str(tmp_path / "reg")])
    assert res.exit_code == 1 and "error: --noise-samples-final must be in [1, --noise-samples=4] (got 9)" in res.stderr
    # ... and one it has no flag for keeps the library's name
    from composable_sql.cli.common import cli_message

    assert cli_message(CsqlError("must be >= 1 (got 0)", field="eval_episodes")) == "eval_episodes must be >= 1 (got 0)"
