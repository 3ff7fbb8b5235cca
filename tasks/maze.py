"""Grid mazes written as text, as gymnasium envs with Discrete cells and moves.

A maze is text, one row per line: ``#`` wall, ``.`` free, ``S`` start, ``G`` goal
(exactly one of each). A file may hold a second layout, the *change*, after a line
of dashes (``---``, optionally ``--- after N`` episodes, then any comment); it replaces the first
layout after N episodes (or when ``apply_change()`` is called) and must keep the
maze's size. Cells outside the grid count as walls.

Observation: the cell index ``row * width + col`` (Discrete(H * W); walls are never
occupied, so the space stays the same when a change adds a wall). Actions: 4 moves
(up, right, down, left) or 8 (plus diagonals, no corner cutting). A move into a
wall stays put. With probability ``slip`` the chosen move is replaced by one drawn
uniformly from all moves. Reward per step: ``-step_cost``, plus ``goal_reward`` on
entering G, which terminates the episode.

``MazeEnv.mdp(alpha)`` gives the exact arrays (P[s, a, s'], R[s, a]) of this dynamics for
``composable_sql.maxent.soft_vi``. Task names: ``maze-two-routes``, ``maze-large`` (and
``-blocked`` variants that start in the changed layout), and ``maze:FILE`` for a
user's maze file: importing this module registers a resolver for those names
(``registry.register_resolver``), so every command that takes ``--task`` loads maze
files with no extra option.
"""

from __future__ import annotations

import re
from collections import deque
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from composable_sql.errors import CsqlError
from composable_sql.tasks.catalog import TaskSpec, register_resolver, register_task

MAZE_DIR = Path(__file__).parent / "mazes"
MAZE_PREFIX = "maze:"
CHARS = {"#": "wall", ".": "free", "S": "start", "G": "goal"}
MOVES: tuple[tuple[int, int], ...] = ((-1, 0), (0, 1), (1, 0), (0, -1), (-1, 1), (1, 1), (1, -1), (-1, -1))
"""(d_row, d_col) of each action: up, right, down, left, then up-right, down-right, down-left, up-left."""
MOVE_NAMES = ("up", "right", "down", "left", "up-right", "down-right", "down-left", "up-left")
_SEPARATOR = re.compile(r"^-{3,}(?:\s*after\s+(\d+)\b)?.*$")
"""``---`` starts the change layout; ``--- after N`` also sets change_after; the rest is a comment."""


@dataclass(frozen=True)
class MazeLayout:
    """One parsed layout: walls [H, W] bool, start and goal as (row, col), 0-based."""

    walls: np.ndarray
    start: tuple[int, int]
    goal: tuple[int, int]
    row_offset: int = 0
    """0-based line of the layout's first row in its text (for error messages)."""

    @property
    def shape(self) -> tuple[int, int]:
        return self.walls.shape  # type: ignore[return-value]

    def text(self) -> str:
        rows = [["#" if w else "." for w in row] for row in self.walls]
        rows[self.start[0]][self.start[1]] = "S"
        rows[self.goal[0]][self.goal[1]] = "G"
        return "\n".join("".join(r) for r in rows)


@dataclass(frozen=True)
class MazeFile:
    """A maze as read from text: its layout, the optional change and when it applies."""

    layout: MazeLayout
    change: MazeLayout | None = None
    change_after: int | None = None
    source: str = "<string>"


def _rc(row: int, col: int) -> str:
    return f"row {row + 1}, column {col + 1}"


def parse_layout(lines: list[str], source: str, first_row: int = 0) -> MazeLayout:
    """Parse rows of maze characters; raise a CsqlError naming the problem and its row/column.

    ``first_row`` is the 0-based line number of ``lines[0]`` in the text, so messages
    point at the line a user sees in the file.
    """
    if not lines:
        raise CsqlError(f"maze {source}: no rows (a maze needs at least one row of #.SG)")
    width = len(lines[0])
    starts, goals = [], []
    for i, line in enumerate(lines):
        r = first_row + i
        if len(line) != width:
            raise CsqlError(
                f"maze {source}: ragged rows: row {r + 1} has {len(line)} characters, "
                f"row {first_row + 1} has {width} (trailing spaces not counted)"
            )
        for c, ch in enumerate(line):
            if ch not in CHARS:
                raise CsqlError(
                    f"maze {source}: unknown character {ch!r} at {_rc(r, c)} (use # wall, . free, S start, G goal)"
                )
            if ch == "S":
                starts.append((i, c))
            elif ch == "G":
                goals.append((i, c))
    for what, found in (("start S", starts), ("goal G", goals)):
        if not found:
            raise CsqlError(f"maze {source}: no {what}")
        if len(found) > 1:
            (r0, c0), (r1, c1) = found[0], found[1]
            raise CsqlError(
                f"maze {source}: more than one {what}: at {_rc(first_row + r0, c0)} and {_rc(first_row + r1, c1)}"
            )
    walls = np.array([[ch == "#" for ch in line] for line in lines], dtype=bool)
    return MazeLayout(walls, starts[0], goals[0], first_row)


def parse_maze(text: str, source: str = "<string>") -> MazeFile:
    """Parse a maze text: one layout, optionally ``---`` [``after N``] and a change layout.

    Trailing whitespace and blank lines around a layout are ignored. Errors name the
    problem and the row/column (the line number in ``text``, 1-based).
    """
    lines = [line.rstrip() for line in text.splitlines()]
    seps = [i for i, line in enumerate(lines) if _SEPARATOR.match(line)]
    if len(seps) > 1:
        raise CsqlError(f"maze {source}: more than one change separator (rows {seps[0] + 1} and {seps[1] + 1})")
    bounds = [(0, len(lines))] if not seps else [(0, seps[0]), (seps[0] + 1, len(lines))]
    change_after = None
    if seps and (n := _SEPARATOR.match(lines[seps[0]]).group(1)) is not None:  # type: ignore[union-attr]
        change_after = int(n)
    layouts = []
    for k, (lo, hi) in enumerate(bounds):
        while lo < hi and not lines[lo]:
            lo += 1
        while hi > lo and not lines[hi - 1]:
            hi -= 1
        for r in range(lo, hi):
            if not lines[r]:
                raise CsqlError(f"maze {source}: blank row {r + 1} inside the maze")
        name = source if k == 0 else f"{source} (change)"
        layouts.append(parse_layout(lines[lo:hi], name, lo))
    layout = layouts[0]
    change = layouts[1] if len(layouts) > 1 else None
    if change is not None and change.shape != layout.shape:
        raise CsqlError(
            f"maze {source}: the change layout is {change.shape[0]}x{change.shape[1]} but the maze is "
            f"{layout.shape[0]}x{layout.shape[1]}; a change must keep the maze's size"
        )
    return MazeFile(layout, change, change_after, source)


def load_maze(maze: str | Path | MazeFile) -> MazeFile:
    """A MazeFile from: itself, a shipped maze name (``two_routes``), a path, or maze text."""
    if isinstance(maze, MazeFile):
        return maze
    if isinstance(maze, str) and "\n" in maze:
        return parse_maze(maze)
    shipped = MAZE_DIR / f"{maze}.txt"
    path = shipped if isinstance(maze, str) and shipped.is_file() else Path(maze)
    if not path.is_file():
        names = ", ".join(sorted(p.stem for p in MAZE_DIR.glob("*.txt")))
        raise CsqlError(f"no maze file at {path} (shipped mazes: {names})")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise CsqlError(f"cannot read maze {path}: {e}") from None
    return parse_maze(text, str(path))


def transition_table(walls: np.ndarray, n_actions: int) -> np.ndarray:
    """next_cell[s, a] for deterministic moves, [H*W, A] int64 (walls and edges stay put).

    Diagonal moves need the target and both orthogonal neighbours free (no corner cutting).
    Wall cells map to themselves (they are never occupied).
    """
    h, w = walls.shape

    def free(r: int, c: int) -> bool:
        return 0 <= r < h and 0 <= c < w and not walls[r, c]

    nxt = np.zeros((h * w, n_actions), np.int64)
    for r in range(h):
        for c in range(w):
            s = r * w + c
            for a, (dr, dc) in enumerate(MOVES[:n_actions]):
                ok = free(r, c) and free(r + dr, c + dc)
                if ok and dr and dc:
                    ok = free(r + dr, c) and free(r, c + dc)
                nxt[s, a] = (r + dr) * w + (c + dc) if ok else s
    return nxt


def shortest_path_length(layout: MazeLayout, n_actions: int = 4) -> int | None:
    """Fewest moves from S to G (breadth-first search), None if G is unreachable."""
    h, w = layout.shape
    nxt = transition_table(layout.walls, n_actions)
    start, goal = layout.start[0] * w + layout.start[1], layout.goal[0] * w + layout.goal[1]
    dist = {start: 0}
    queue = deque([start])
    while queue:
        s = queue.popleft()
        if s == goal:
            return dist[s]
        for s2 in nxt[s]:
            if int(s2) not in dist:
                dist[int(s2)] = dist[s] + 1
                queue.append(int(s2))
    return None


class MazeEnv(gym.Env):
    """A grid maze (see the module docstring). Observation: cell index; action: a move."""

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(
        self,
        maze: str | Path | MazeFile = "two_routes",
        moves: int = 4,
        slip: float = 0.0,
        step_cost: float = 0.05,
        goal_reward: float = 1.0,
        change_after: int | None = None,
        changed: bool = False,
        render_mode: str | None = None,
    ):
        """maze: shipped name, path, text or MazeFile. moves: 4 or 8. slip: probability in [0, 1)
        that the move is replaced by a uniformly drawn one. step_cost, goal_reward: reward units.
        change_after: episodes in the first layout before the change (default: the file's
        ``--- after N``; None: only ``apply_change()``). changed: start in the change layout.
        """
        if moves not in (4, 8):
            raise CsqlError(f"moves must be 4 or 8 (got {moves})")
        if not 0.0 <= slip < 1.0:
            raise CsqlError(f"slip must be in [0, 1) (got {slip})")
        if step_cost < 0:
            raise CsqlError(f"step_cost must be >= 0 (got {step_cost})")
        if render_mode not in (None, "ansi"):
            raise CsqlError(f"render_mode must be None or 'ansi' (got {render_mode!r})")
        self.maze = load_maze(maze)
        self.n_moves, self.slip = moves, float(slip)
        self.step_cost, self.goal_reward = float(step_cost), float(goal_reward)
        self.change_after = self.maze.change_after if change_after is None else change_after
        if (changed or self.change_after is not None) and self.maze.change is None:
            raise CsqlError(f"maze {self.maze.source} has no change layout (add a --- line and a second layout)")
        if self.change_after is not None and self.change_after < 0:
            raise CsqlError(f"change_after must be >= 0 episodes (got {self.change_after})")
        self.render_mode = render_mode
        self.height, self.width = self.maze.layout.shape
        self._tables = {}
        for key, lay in (("initial", self.maze.layout), ("change", self.maze.change)):
            if lay is None:
                continue
            if shortest_path_length(lay, moves) is None:
                where = self.maze.source + (" (change)" if key == "change" else "")
                raise CsqlError(
                    f"maze {where}: goal G at {_rc(lay.goal[0] + lay.row_offset, lay.goal[1])} is not reachable "
                    f"from start S at {_rc(lay.start[0] + lay.row_offset, lay.start[1])}"
                )
            self._tables[key] = transition_table(lay.walls, moves)
        self.observation_space = spaces.Discrete(self.height * self.width)
        self.action_space = spaces.Discrete(moves)
        self.changed = bool(changed)
        self._change_pending = False
        self.episodes = 0
        self.state = self.start_cell

    # -- layout -------------------------------------------------------------------
    @property
    def layout(self) -> MazeLayout:
        """The layout in force now (the change once it has been applied)."""
        return self.maze.change if self.changed else self.maze.layout  # type: ignore[return-value]

    @property
    def start_cell(self) -> int:
        return self.cell(*self.layout.start)

    @property
    def goal_cell(self) -> int:
        return self.cell(*self.layout.goal)

    def apply_change(self) -> None:
        """Switch to the change layout now (takes effect at the next reset)."""
        if self.maze.change is None:
            raise CsqlError(f"maze {self.maze.source} has no change layout")
        self._change_pending = True

    def cell(self, row: int, col: int) -> int:
        return row * self.width + col

    def coords(self, cell: int) -> tuple[int, int]:
        return divmod(int(cell), self.width)

    # -- gymnasium API ------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self._change_pending or (self.change_after is not None and self.episodes >= self.change_after):
            self.changed = True
        self.episodes += 1
        self.state = self.start_cell
        return self.state, {"cell": self.coords(self.state), "changed": self.changed}

    def step(self, action):
        a = int(action)
        if not 0 <= a < self.n_moves:
            raise CsqlError(f"action {action!r} is not one of the {self.n_moves} moves")
        slipped = bool(self.slip and self.np_random.random() < self.slip)
        if slipped:
            a = int(self.np_random.integers(self.n_moves))
        self.state = int(self._tables["change" if self.changed else "initial"][self.state, a])
        at_goal = self.state == self.goal_cell
        terms = {"step_cost": -self.step_cost, "goal_reward": self.goal_reward if at_goal else 0.0}
        info = {
            "cell": self.coords(self.state),
            "success": at_goal,
            "slipped": slipped,
            "changed": self.changed,
            "reward_terms": terms,
        }
        return self.state, float(sum(terms.values())), at_goal, False, info

    def render(self):
        if self.render_mode != "ansi":
            return None
        rows = [list(r) for r in self.layout.text().splitlines()]
        r, c = self.coords(self.state)
        rows[r][c] = "A"
        return "\n".join("".join(x) for x in rows)

    # -- exact model --------------------------------------------------------------
    def mdp(self, alpha: float = 0.0, layout: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The maze as arrays for ``maxent.soft_vi.soft_value_iteration``: P [S, A, S'], R [S, A], float64.

        S = H * W cells, A = moves. P includes the slip:
          P[s, a] = (1 - slip) T(s, a) + slip * mean_b T(s, b),
        with T the deterministic move; R[s, a] = -step_cost + goal_reward * P(s' = G | s, a)
        (the expected reward). Entering G ends the episode; the solver's convention has no
        terminal flag (rows sum to 1), so G and every wall cell are absorbing self-loops with
        reward -alpha log A. Their soft value is then exactly 0, the value of an ended
        episode: V = alpha log A + R + gamma V  =>  V = 0 (docs/design.md). Pass the ``alpha``
        you solve with (0 for the hard optimum). ``layout``: 'initial', 'change' or None
        (the one in force now).
        """
        key = layout or ("change" if self.changed else "initial")
        if key not in self._tables:
            raise CsqlError(f"maze {self.maze.source} has no {key!r} layout")
        if not alpha >= 0:
            raise CsqlError(f"alpha must be >= 0 (got {alpha})")
        lay = self.maze.layout if key == "initial" else self.maze.change
        nxt = self._tables[key]
        n_s, n_a = nxt.shape
        det = np.zeros((n_s, n_a, n_s))
        det[np.arange(n_s)[:, None], np.arange(n_a)[None, :], nxt] = 1.0
        p = (1.0 - self.slip) * det + self.slip * det.mean(axis=1, keepdims=True)
        goal = self.cell(*lay.goal)
        r = -self.step_cost + self.goal_reward * p[:, :, goal]
        absorbing = lay.walls.reshape(-1).copy()
        absorbing[goal] = True
        idx = np.flatnonzero(absorbing)
        p[idx] = 0.0
        p[idx, :, idx] = 1.0
        r[idx] = -alpha * np.log(n_a)
        return p, r

    def live_cells(self, layout: str | None = None) -> np.ndarray:
        """[S] bool: cells an episode can occupy (free, reachable from S, not G)."""
        key = layout or ("change" if self.changed else "initial")
        lay = self.maze.layout if key == "initial" else self.maze.change
        nxt = self._tables[key]
        seen = np.zeros(nxt.shape[0], bool)
        start = self.cell(*lay.start)
        seen[start] = True
        queue = deque([start])
        goal = self.cell(*lay.goal)
        while queue:
            s = queue.popleft()
            if s == goal:
                continue
            for s2 in nxt[s]:
                if not seen[s2]:
                    seen[s2] = True
                    queue.append(int(s2))
        seen[goal] = False
        return seen


def maze_horizon(maze: MazeFile) -> int:
    """A default episode length: four times the free cells, at least 50 steps."""
    return max(50, 4 * int((~maze.layout.walls).sum()))


def file_maze_spec(path: str) -> TaskSpec:
    """The task ``maze:PATH`` for a user's maze file (parsed now, so errors show early)."""
    maze = load_maze(Path(path))
    MazeEnv(maze)  # validates reachability
    return TaskSpec(
        name=f"{MAZE_PREFIX}{path}",
        factory=partial(MazeEnv, maze=Path(path)),
        horizon=maze_horizon(maze),
        description=f"maze from {path}",
        **_MAZE_DEFAULTS,
    )


def task_with_maze(task: str, maze: Path | None) -> str:
    """The task name a command's ``--maze FILE`` option stands for (``maze:FILE``)."""
    if maze is None:
        return task
    if not Path(maze).is_file():
        raise CsqlError(f"no maze file at {maze}")
    return f"{MAZE_PREFIX}{maze}"


def _resolve_maze_file(name: str) -> TaskSpec | None:
    """``maze:FILE`` names: a user's maze, read on every lookup (not registered with gymnasium)."""
    if name.startswith(MAZE_PREFIX) and len(name) > len(MAZE_PREFIX):
        return file_maze_spec(name[len(MAZE_PREFIX):])
    return None


_MAZE_DEFAULTS = dict(
    action="discrete",
    default_alpha=0.01,
    default_steps=20_000,
    reward_terms=("step_cost", "goal_reward"),
    train_overrides={"warmup_steps": 1000, "learning_starts": 500, "eval_every": 2000, "eval_episodes": 20},
)

register_resolver(_resolve_maze_file)

for _name, _file, _horizon, _desc in (
    ("maze-two-routes", "two_routes", 30, "maze, a short and a long route to G (change: short route walled)"),
    ("maze-large", "large", 100, "19x19 maze with several routes (change: shortest route walled)"),
):
    register_task(TaskSpec(name=_name, factory=partial(MazeEnv, maze=_file), horizon=_horizon,
                           description=_desc, **_MAZE_DEFAULTS))
    register_task(TaskSpec(name=f"{_name}-blocked", factory=partial(MazeEnv, maze=_file, changed=True),
                           horizon=_horizon, description=f"{_name} after its change", **_MAZE_DEFAULTS))
