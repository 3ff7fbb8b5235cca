"""``csql compose A B [C ...]``: compose registry entries by Q-addition into a new ``composed`` entry.

Thin: parse, call ``composable_sql.composition.entry.compose_entry``, save, print.
"""

from __future__ import annotations

import shlex
import sys
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from composable_sql.cli import RegistryOpt
from composable_sql.errors import CsqlError

out_console = Console()


def compose(
    parents: Annotated[list[str], typer.Argument(help="Two or more entries (name, name@VERSION, folder or .pt).")],
    weights: Annotated[
        str | None, typer.Option(help="Comma-separated weights, one per entry (default: the mean 1/n; 1,1 = sum).")
    ] = None,
    name: Annotated[str | None, typer.Option(help="Entry name (default: the parents' names joined by '+').")] = None,
    fit_steps: Annotated[int, typer.Option(help="Sampler-fit gradient steps (continuous; no env steps).")] = 500,
    warm_start: Annotated[
        str | None, typer.Option(help="Start the composed sampler from this parent's sampler (one of the entries).")
    ] = None,
    batch: Annotated[int, typer.Option(help="States per sampler-fit step.")] = 128,
    seed: Annotated[int, typer.Option(help="Seed of the sampler fit, bounds and evaluation.")] = 0,
    bounds: Annotated[bool, typer.Option(help="Compute the bound report for the card.")] = True,
    correct: Annotated[bool | None, typer.Option(
        "--correct/--no-correct",
        help="Fit the divergence correction C (energy Q_Sigma - C) on the parents' stored transitions (default: "
             "whenever every parent stores them).")] = None,
    correction_iterations: Annotated[int, typer.Option(help="Fitted iterations of the correction C.")] = 40,
    bound_iterations: Annotated[int, typer.Option(help="Fitted iterations of the bound network.")] = 30,
    eval_episodes: Annotated[int, typer.Option(help="Episodes on the combined task (0: no evaluation).")] = 20,
    registry: RegistryOpt = None,
    device: Annotated[str, typer.Option(help="cpu or cuda[:N].")] = "cpu",
    threads: Annotated[int, typer.Option(help="torch CPU threads (0: torch's default).")] = 0,
):
    """Compose entries by adding their soft Q-functions; store a `composed` entry with a bound report."""
    from composable_sql.cli.checks import check_seed
    from composable_sql.cli.common import set_threads
    from composable_sql.composition.entry import compose_entry, load_parent
    from composable_sql.composition.qsum import parse_weights
    from composable_sql.storage.paths import check_registry_root
    from composable_sql.storage.registry import entry_name_for_task
    from composable_sql.training.algos import resolve_device

    set_threads(threads)
    check_seed(seed)
    if len(parents) < 2:
        raise CsqlError(f"compose needs at least two entries (got {len(parents)})")
    if weights is not None and not weights.strip():
        raise CsqlError("--weights is empty; give one weight per entry, e.g. 1,1 (or leave it out for the mean)")
    if name is not None and not name.strip():
        raise CsqlError("--name must not be empty")
    if batch <= 0 or eval_episodes < 0 or bound_iterations <= 0 or correction_iterations <= 0:
        raise CsqlError("--batch, --bound-iterations and --correction-iterations must be positive, "
                        "--eval-episodes >= 0")
    w = parse_weights(weights)
    device = resolve_device(device)
    reg = check_registry_root(registry, write=True)
    loaded = [load_parent(ref, reg, device) for ref in parents]
    seen: dict[tuple, str] = {}  # one policy given twice: a, a again, a@1, its folder, its .pt
    for ref, p in zip(parents, loaded, strict=True):
        key = ((p.card.get("files") or {}).get("weights.safetensors") or ref, p.card.get("task"))
        if key in seen:
            hint = "give it once" if weights is not None else "give it once; to weight an entry, use --weights"
            raise CsqlError(f"{seen[key]} and {ref} are the same policy, given twice; {hint}")
        seen[key] = ref
    warm = None
    if warm_start is not None:
        matches = [i for i, ref in enumerate(parents) if warm_start in (ref, loaded[i].ref)]
        if not matches:
            raise CsqlError(
                f"--warm-start {warm_start!r} is not one of the entries being composed ({', '.join(parents)})"
            )
        warm = matches[0]
    if name is None:
        stems = [str(p.card.get("name") or p.card.get("task") or "policy") for p in loaded]
        name = entry_name_for_task("+".join(stems))
    reg.check_can_save(name)  # valid, and its folder can take a new version (before the fit)
    command = "csql " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    res = compose_entry(loaded, w, fit_steps, warm, seed, batch, bounds=bounds, eval_episodes=eval_episodes,
                        command=command, bound_iterations=bound_iterations,
                        correct=correct, correction_iterations=correction_iterations)
    entry = reg.save(name, res.policy, res.card, res.states, res.transitions)
    _summary(res.card, entry, eval_episodes)


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _summary(card: dict, entry, eval_episodes: int = 1) -> None:
    table = Table(title=escape(f"composed {entry.ref}"), show_header=True)
    table.add_column("")
    table.add_column("value", justify="right")
    for p in card["parents"]:
        table.add_row(escape(f"parent {p['ref']}"), escape(f"weight {p['weight']:.4g} (task {p['task']})"))
    fit = card.get("fit") or {}
    if fit:
        warm = f", warm start {fit['warm_start']}" if fit.get("warm_start") else ""
        n_pre = fit.get("steps_before_correction")
        pre = f" (+ {n_pre} before the correction)" if n_pre else ""
        table.add_row("sampler fit", f"{fit['steps']} gradient steps{pre} on {fit['states']} states{warm}, "
                                     f"{fit['wall_s']:.1f} s, 0 env steps")
    else:
        table.add_row("policy", "exact: softmax(Q_Sigma / alpha)")
    corr = card.get("correction")
    if corr:
        table.add_row("divergence correction", f"C fitted on {corr['transitions']} transitions, mean target "
                                               f"{_fmt(corr['final_target_mean'])} (reward units), 0 env steps "
                                               "(--no-correct: none)")

    for note in card.get("notes") or []:
        table.add_row("note", escape(note))
    b = card.get("bounds") or {}
    if b.get("available"):
        table.add_row("per-step gap g (mean / max)", f"{_fmt(b['step_gap']['mean'])} / {_fmt(b['step_gap']['max'])}")
        table.add_row("global C bound gap / Lemma 1", f"{_fmt(b['global']['c_gap'])} / {_fmt(b['global']['c_lemma1'])}")
        for key in ("fitted", "exact"):
            if key in b:
                f = b[key]
                table.add_row(f"{key} C at start (E_pi) gap / Lemma 1",
                              f"{_fmt(f['c_gap']['start_mean_over_pi'])} / {_fmt(f['c_lemma1']['start_mean_over_pi'])}")
                table.add_row(f"{key} D at start (E_pi) gap / Thm 1",
                              f"{_fmt(f['d_gap']['start_mean_over_pi'])} / {_fmt(f['d_lemma1']['start_mean_over_pi'])}")
        table.add_row("units", "reward units")
    elif b:
        table.add_row("bounds", escape(str(b.get("reason", "not available"))))
    m = card.get("metrics") or {}
    if m:
        shown = {k: v for k, v in m.items() if k not in ("task", "episodes") and not isinstance(v, dict)}
        table.add_row(escape(f"eval on {m['task']} ({m['episodes']} episodes)"),
                      escape(", ".join(f"{k} {_fmt(v)}" for k, v in shown.items())))
    elif eval_episodes == 0:
        table.add_row("eval", "skipped (--eval-episodes 0)")
    else:
        table.add_row("eval", "no combined task is known for these parents")
    out_console.print(table)
    greedy = (card.get("acting") or {}).get("greedy", 0)
    if card.get("action") == "continuous":
        out_console.print(f"acting greedily: best of {greedy} per sampler by energy (the card's acting mode, used by "
                          "csql eval and csql rollout; --greedy 0 samples)" if greedy else
                          "acting: sampled from the composed sampler", markup=False, highlight=False, soft_wrap=True)
    out_console.print(f"saved [bold]{escape(entry.ref)}[/bold] ({escape(str(entry.path))})", highlight=False)
    if m:
        out_console.print(f"evaluate: csql eval {entry.ref} --task {m['task']}", markup=False, highlight=False)
        if card.get("action") == "continuous":
            out_console.print(f"watch:    csql rollout {entry.ref} --task {m['task']}", markup=False,
                              highlight=False)


def register(app: typer.Typer) -> None:
    """Add ``compose`` to the ``csql`` app."""
    from composable_sql.cli.common import cli_errors

    app.command("compose")(cli_errors(compose))
