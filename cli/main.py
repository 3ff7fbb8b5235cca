"""The ``csql`` command line: parse, call the library, print. Errors are one line."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from composable_sql.cli import RegistryLookupOpt, RegistryOpt
from composable_sql.cli.common import (
    acting_greedy,
    card_task,
    check_checkpoint,
    check_greedy,
    check_greedy_flag,
    cli_errors,
    err_console,
    load,
    out_console,
    print_metrics,
    recorder,
    set_threads,
    task_name,
)
from composable_sql.errors import CsqlError

app = typer.Typer(
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    help="Maximum-entropy RL skills that can be stored, composed and transferred.",
)


# --------------------------------------------------------------------------- train
@app.command()
@cli_errors
def train(
    task: Annotated[str | None, typer.Option(help="Task name (see `csql tasks`; default: multigoal).")] = None,
    maze: Annotated[Path | None, typer.Option(help="A maze file (the same as --task maze:FILE).")] = None,
    algo: Annotated[str, typer.Option(help="Learner: sql | ddpg (discrete tasks: see `csql tasks`).")] = "sql",
    steps: Annotated[int | None, typer.Option(help="Env steps (default: the task's suggestion).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    alpha: Annotated[float | None, typer.Option(help="Temperature (default: the task's).")] = None,
    reward_scale: Annotated[float | None, typer.Option(help="Alias: alpha = 1 / reward_scale.")] = None,
    out: Annotated[
        Path | None, typer.Option(help="Write a plain policy folder here instead of a registry entry.")
    ] = None,
    overwrite: Annotated[
        bool, typer.Option(help="Replace an existing --out policy folder or --checkpoint file.")
    ] = False,
    entry_name: Annotated[
        str | None, typer.Option("--name", help="Registry entry name (default: the task name).")
    ] = None,
    registry: RegistryOpt = None,
    device: Annotated[str, typer.Option(help="cpu or cuda[:N].")] = "cpu",
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Config override key=value (see `csql config`); repeatable.")
    ] = None,
    eval_every: Annotated[int | None, typer.Option(help="Env steps between evaluations.")] = None,
    eval_episodes: Annotated[int | None, typer.Option(help="Episodes per evaluation.")] = None,
    checkpoint: Annotated[Path | None, typer.Option(help="Write a resumable checkpoint here.")] = None,
    checkpoint_every: Annotated[int, typer.Option(help="Env steps between checkpoints (0: at the end).")] = 0,
    resume: Annotated[Path | None, typer.Option(help="Resume from this checkpoint (to --steps in total).")] = None,
    threads: Annotated[int, typer.Option(help="torch CPU threads (0: torch's default).")] = 0,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
    record_every: Annotated[int, typer.Option(
        help="Write a Rerun recording of one evaluation episode every K env steps, at evaluation points, "
             "to recordings/<name>-seed<S>-step<t>.rrd (0: never).")] = 0,
    prefill: Annotated[str | None, typer.Option(
        help="Pre-fill the replay with this entry's stored transitions (name[@v], folder or .pt), relabelled "
             "with the task's reward (default on the arm family tasks: the packaged arm exploration data).")] = None,
    no_prefill: Annotated[bool, typer.Option(
        "--no-prefill", help="Start with an empty replay (no packaged pre-fill on the arm family tasks).")] = False,
):
    """Train a policy on a task and save it as a registry entry (or a policy folder with --out)."""
    from composable_sql.config_fields import set_key
    from composable_sql.storage.cards import trained_card
    from composable_sql.storage.paths import check_registry_root, check_writable
    from composable_sql.storage.policy_folder import save_policy
    from composable_sql.tasks import get_task, make_env
    from composable_sql.training.algos import prepare, train_on_task
    from composable_sql.training.progress import training_progress

    task = task_name(task, maze)
    set_threads(threads)
    spec = get_task(task)
    if (alpha is not None or reward_scale is not None) and any(set_key(o) == "alpha" for o in set_ or []):
        raise CsqlError("give the temperature once: --alpha / --reward-scale or --set alpha=..., not both")
    if reward_scale is not None:
        if alpha is not None:
            raise CsqlError("give --alpha or --reward-scale, not both")
        if not reward_scale > 0:
            raise CsqlError(f"--reward-scale must be > 0 (got {reward_scale})")
        alpha = 1.0 / reward_scale
    loop_opts = {"eval_every": eval_every, "eval_episodes": eval_episodes, "checkpoint_every": checkpoint_every}
    loop = {k: v for k, v in loop_opts.items() if v is not None}
    run_args = (task, algo, steps, seed, alpha, set_, loop, device)
    # seed, steps, alpha, the loop values and --set: checked by the library (the error names the field, shown as its
    # flag); before the paths (nothing is created for a bad number), again in train_on_task
    _, algo_obj, cfg, tcfg, _ = prepare(*run_args)
    if resume is not None:
        from composable_sql.training.loop import check_checkpoint_file

        check_checkpoint_file(resume)  # garbage is one line now, before any warning or note
    check_checkpoint(checkpoint, checkpoint_every, resume, overwrite)
    if out is not None:
        from composable_sql.storage.policy_folder import check_policy_out

        check_policy_out(out, overwrite)
    if entry_name is not None and not entry_name.strip():
        raise CsqlError("--name must not be empty")
    reg = None
    if out is None:
        from composable_sql.storage.registry import entry_name_for_task, validate_name

        reg = check_registry_root(registry, write=True)
        entry_name = validate_name(entry_name) if entry_name else entry_name_for_task(task)
        reg.check_can_save(entry_name)  # names with '/' live in flattened folders
    elif entry_name is not None or registry is not None:
        raise CsqlError("--name and --registry make a registry entry; they do not apply with --out")
    else:
        check_writable(out, "--out", folder=True)
    env = make_env(task)  # for the card; made now, so that tasks that cannot be combined fail before any warning
    rows = record = None
    if prefill is not None and no_prefill:
        raise CsqlError("give --prefill REF or --no-prefill, not both")
    if prefill is not None:
        from composable_sql.training.prefill import check_prefill_run, load_prefill

        check_prefill_run(algo_obj.action, algo, resume)  # before the source is read
        rows, record = load_prefill(prefill, reg if reg is not None else check_registry_root(None), spec, env,
                                    cfg.replay_size)
        out_console.print(f"pre-filled the replay with {record['transitions']} transitions of {record['ref']} "
                          f"(task {record['task']}), relabelled with {task}'s reward", markup=False,
                          highlight=False, soft_wrap=True)
    elif not no_prefill and algo_obj.action == "continuous" and spec.default_prefill:
        from composable_sql.training.prefill import packaged_prefill

        rows, record = packaged_prefill(spec, env, cfg.replay_size)
        if resume is not None:  # the checkpoint's replay holds them; its metadata must name the same source
            rows = None
        else:
            out_console.print(f"pre-filled the replay with {record['transitions']} transitions of the packaged "
                          f"{spec.default_prefill} data ({record['task']}, {record['env_steps']} env steps, seed "
                              f"{record['seed']}), relabelled with {task}'s reward (--no-prefill: none)",
                              markup=False, highlight=False, soft_wrap=True)
    if algo_obj.replay and tcfg.steps <= tcfg.learning_starts:
        err_console.print(
            f"[yellow]warning:[/yellow] --steps {tcfg.steps} <= learning_starts {tcfg.learning_starts}: no gradient "
            "update will happen (lower it with --set learning_starts=N --set warmup_steps=N)",
            highlight=False, soft_wrap=True,
        )
    n_steps = tcfg.steps
    on_eval = recorder(record_every, task, spec, entry_name or (out.name if out else task), tcfg)
    if quiet:
        result = train_on_task(*run_args, checkpoint=checkpoint, resume=resume, on_eval=on_eval, prefill=rows,
                               prefill_record=record)
    else:
        with training_progress(n_steps, f"{algo} {task}") as bar:
            result = train_on_task(*run_args, progress=bar, checkpoint=checkpoint, resume=resume, on_eval=on_eval,
                                   prefill=rows, prefill_record=record)
    command = "csql " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    card = trained_card(spec, env, result, algo, command)
    if record is not None:
        card["prefill"] = record
    if reg is None:
        path = save_policy(out, result.policy, card, result.replay_states, overwrite=overwrite,
                           transitions=result.replay_transitions)
        shown, png, saved = path, f"{path}/plot.png", str(path)
    else:
        entry = reg.save(entry_name, result.policy, card, result.replay_states, result.replay_transitions)
        png = f"{entry.name.replace('/', '-')}-v{entry.version}.png"  # a new file per entry: -o is never overwritten
        path, saved = entry.path, f"{entry.ref} ({entry.path})"
        shown = entry.ref if registry is None else path
    print_metrics(result.result.final, f"{algo} on {task} after {result.result.steps} steps")
    out_console.print(f"saved [bold]{escape(saved)}[/bold]", highlight=False, soft_wrap=True)
    out_console.print(f"evaluate: csql eval {shown} --task {task}", markup=False, highlight=False, soft_wrap=True)
    if spec.action == "continuous":  # csql rollout records continuous policies (a Rerun .rrd)
        out_console.print(f"watch:    csql rollout {shown} --task {task}", markup=False, highlight=False,
                          soft_wrap=True)
    out_console.print(f"plot:     csql plot {shown} --task {task} -o {png}", markup=False, highlight=False,
                      soft_wrap=True)


# --------------------------------------------------------------------------- eval


@app.command("eval")
@cli_errors
def eval_cmd(
    path: Annotated[Path, typer.Argument(help="Policy folder, .pt file, or registry entry (name or name@v).")],
    task: Annotated[str | None, typer.Option(help="Task to evaluate on (default: the policy's own task).")] = None,
    maze: Annotated[Path | None, typer.Option(help="A maze file (the same as --task maze:FILE).")] = None,
    episodes: Annotated[int, typer.Option(help="Number of episodes.")] = 100,
    seed: Annotated[int, typer.Option(help="Evaluation seed.")] = 0,
    deterministic: Annotated[bool, typer.Option(help="Act with xi = 0 instead of sampling.")] = False,
    greedy: Annotated[int | None, typer.Option(
        help="Act best-of-N by Q: N particles per sampler (composed: also its parts' samplers); 0: sample "
             "(default: the card's acting mode: composed continuous entries 64, others 0).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object on stdout.")] = False,
    device: Annotated[str, typer.Option(help="cpu or cuda[:N].")] = "cpu",
    registry: RegistryLookupOpt = None,
):
    """Roll a saved policy out and print its metrics (a table, or JSON)."""
    from composable_sql.cli.checks import check_seed
    from composable_sql.evaluation import rollout, summarize
    from composable_sql.storage.spaces import check_spaces
    from composable_sql.tasks import get_task, make_env

    task = task_name(task, maze, default=None)
    if episodes <= 0:
        raise CsqlError(f"--episodes must be positive (got {episodes})")
    check_seed(seed)
    check_greedy_flag(greedy or 0, deterministic)
    if task is not None:
        get_task(task)  # an unknown task fails before the policy is read
    policy, card = load(path, device, registry)
    task = task or card_task(card, path)
    spec = get_task(task)
    env = make_env(task)
    check_spaces(card, env)
    greedy = acting_greedy(greedy, card, deterministic, quiet=as_json)
    check_greedy(policy, greedy)
    metrics = summarize(rollout(policy, env, episodes, seed, deterministic, greedy=greedy), spec.metrics)
    metrics = {"task": task, "policy": str(path), "greedy": greedy, **metrics}
    if as_json:
        from composable_sql.storage.policy_folder import strict_json

        typer.echo(strict_json(metrics))
    else:
        print_metrics(metrics, f"{path} on {task}")


# --------------------------------------------------------------------------- plot
@app.command()
@cli_errors
def plot(
    path: Annotated[Path, typer.Argument(help="Policy folder, .pt file, or registry entry (name or name@v).")],
    task: Annotated[str | None, typer.Option(help="Task to draw it on (default: the policy's own task).")] = None,
    maze: Annotated[Path | None, typer.Option(help="A maze file (the same as --task maze:FILE).")] = None,
    output: Annotated[Path, typer.Option("-o", "--output", help="PNG file to write.")] = Path("plot.png"),
    seed: Annotated[int, typer.Option(help="Seed of the plotted rollouts.")] = 0,
    episodes: Annotated[int | None, typer.Option(
        help="Trajectories to draw (default: 100 on multigoal and mazes, 10 on other tasks).")] = None,
    greedy: Annotated[int | None, typer.Option(
        help="Continuous tasks: act best-of-N by Q (N particles per sampler); 0: sample (default: the card's "
             "acting mode).")] = None,
    registry: RegistryLookupOpt = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing -o file.")] = False,
):
    """Draw a policy: multigoal trajectories + Q landscapes; maze V and pi; arm paths and the training curve."""
    from composable_sql.cli.checks import check_seed
    from composable_sql.storage.paths import check_new_file
    from composable_sql.storage.spaces import check_spaces
    from composable_sql.tasks import get_task, make_env

    task = task_name(task, maze, default=None)
    if task is not None:
        get_task(task)
    if output.suffix.lower() != ".png":
        raise CsqlError(f"-o must name a .png file (got {output})")
    if episodes is not None and episodes <= 0:
        raise CsqlError(f"--episodes must be positive (got {episodes})")
    check_seed(seed)
    check_greedy_flag(greedy or 0, False)
    check_new_file(output, "-o", overwrite)
    policy, card = load(path, registry=registry)
    task = task or card_task(card, path)
    spec = get_task(task)
    if greedy is None and not (task == "multigoal" or spec.action == "discrete"):
        greedy = acting_greedy(None, card)
    greedy = greedy or 0
    if greedy and (task == "multigoal" or spec.action == "discrete"):
        raise CsqlError("--greedy is for the continuous-task plot (not multigoal or mazes)")
    env = make_env(task)
    check_spaces(card, env)
    if task == "multigoal":
        from composable_sql.figures.multigoal import plot_multigoal

        plot_multigoal(policy, env, output, episodes=episodes or 100, seed=seed)
    elif spec.action == "discrete":
        from composable_sql.figures.maze import plot_discrete

        plot_discrete(policy, env, output, episodes=episodes or 100, seed=seed)
    else:
        from composable_sql.figures.continuous import plot_continuous

        check_greedy(policy, greedy)
        plot_continuous(policy, env, output, episodes=episodes or 10, seed=seed, greedy=greedy,
                        curve=card.get("curve"), title=f"{card.get('task', path)} on {task}")
    out_console.print(f"wrote {output}", markup=False, highlight=False, soft_wrap=True)


# --------------------------------------------------------------------------- info
@app.command()
@cli_errors
def tasks(as_json: Annotated[bool, typer.Option("--json")] = False):
    """List the known tasks with their defaults."""
    from composable_sql.tasks import get_task, task_names

    rows = [get_task(n) for n in task_names()]
    if as_json:
        typer.echo(json.dumps([
            {"name": s.name, "action": s.action, "horizon": s.horizon, "default_alpha": s.default_alpha,
             "default_steps": s.default_steps, "reward_terms": list(s.reward_terms), "description": s.description}
            for s in rows
        ]))
        return
    table = Table("task", "actions", "horizon", "alpha", "steps", "description")
    for s in rows:
        table.add_row(s.name, s.action, str(s.horizon), f"{s.default_alpha:g}", str(s.default_steps), s.description)
    out_console.print(table)


@app.command()
@cli_errors
def config(
    algo: Annotated[str, typer.Option(help="Algo whose config to show.")] = "sql",
    task: Annotated[str | None, typer.Option(help="Show the values used on this task.")] = None,
):
    """Show every learner and loop setting with its default and meaning (for --set)."""
    from dataclasses import asdict

    from composable_sql.config_fields import field_docs
    from composable_sql.tasks import get_task
    from composable_sql.training.algos import build_configs, check_algo_fits, get_algo
    from composable_sql.training.loop import TrainConfig

    algo_obj = get_algo(algo)
    cfg, tcfg = algo_obj.config_cls(), TrainConfig()
    if task is not None:
        check_algo_fits(algo_obj, get_task(task))
        cfg, tcfg = build_configs(get_task(task), algo_obj)
    for title, obj, cls in (("learner (--set key=value)", cfg, algo_obj.config_cls), ("loop", tcfg, TrainConfig)):
        table = Table("field", "value", "meaning", title=f"{algo} {title}")
        docs = field_docs(cls)
        for k, v in asdict(obj).items():
            table.add_row(k, str(v), docs.get(k, ""))
        out_console.print(table)


from composable_sql.cli.discrete import register as _register_discrete  # noqa: E402

_register_discrete(app)
from composable_sql.cli.registry_cmds import registry_app  # noqa: E402

app.add_typer(registry_app, name="registry")
__import__("composable_sql.cli.compose_cmds", fromlist=["register"]).register(app)  # csql compose
__import__("composable_sql.cli.rollout_cmds", fromlist=["register"]).register(app)  # csql rollout
__import__("composable_sql.cli.finetune_cmds", fromlist=["register"]).register(app)  # csql finetune
__import__("composable_sql.cli.sweep_cmds", fromlist=["register"]).register(app)  # csql sweep, sweep-report


def main() -> None:
    app()


if __name__ == "__main__":
    main()
