"""The dynamic-maze illustration: one 9x9 V2 maze drawn in both gate states with the expert's path.

Input: a dynamic-maze scenario set (``maps`` with both gates closed, ``gates`` (E, 2) = linear cells [A, B],
``scen_swaps`` (N, limit + 1)). The expert (the evaluation's expert-row agent: the V2 expert over (cell, gate
state) for V2 sets) is rolled out with ``record=True`` on the stored scenario, its stored seed and swap
schedule, exactly as in evaluation. Panel g shows the maze with gate g open (green) and the other gate closed
(red); the moves the expert made while gate g was open are drawn solid, coloured by step, the others faint.

Gate state of a move: the swap of step t happens after the motion of a_t (SPEC §1.5), so the move from the
cell of a_t to the cell of a_{t+1} is made in the gate state that held *before* step t; the recorded
``gate_open[t]`` (valid with o_t) is the state after it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from transnet.errors import TransnetError
from transnet.figures.style import GRID_CMAP, draw_grid, draw_start_goal, grid_codes, new_figure, save_figure

MAX_CANDIDATES = 100  # scenarios tried when looking for an episode that succeeds after a swap
GATE_NAMES = ("A", "B")


@dataclass
class ExpertEpisode:
    """One recorded expert episode on a dynamic maze; per-position arrays are (L + 1,)."""

    scenario: int
    base: np.ndarray  # (H, W) uint8, both gates closed
    gates: np.ndarray  # (2,) int64 linear cells [A, B]
    start: int
    goal: int
    positions: np.ndarray  # (L + 1,) linear cells: where a_0 .. a_{L-1} were taken, then the final cell
    move_gate: np.ndarray  # (L,) gate state (0 A open, 1 B open) during the move from positions[t] to [t + 1]
    success: bool
    steps: int
    final_gate: int = 0  # gate state after the last step

    @property
    def swap_steps(self) -> np.ndarray:
        """Steps t whose swap toggled the gate (it happened after the motion of a_t)."""
        after = np.r_[self.move_gate[1:], self.final_gate]
        return np.flatnonzero(after != self.move_gate)


def expert_episodes(sc, rows: np.ndarray, exact_expert: bool = False, agent=None) -> list[ExpertEpisode]:
    """Roll the expert (or ``agent``, any Agent) out on scenarios ``rows`` of a dynamic-maze ScenarioSet in
    one batch and record the episodes."""
    from transnet.domains.sim import rollout
    from transnet.evaluation.agents import make_expert
    from transnet.evaluation.evaluate import build_sim

    sim, _ = build_sim(sc, 1, rows)
    agent = make_expert(sc, exact_expert=exact_expert) if agent is None else agent
    out = rollout(agent, sim, record=True)
    episodes = []
    for i, n in enumerate(rows):
        L = int(out.steps[i])
        positions = np.r_[out.states[i, :L], sim.state[i]].astype(np.int64)
        after = out.gate_open[i, :L].astype(np.int64)  # gate state after step t
        before = np.r_[0, after[:-1]]  # every episode starts with gate A open
        env = int(sc.scen_env[n])
        episodes.append(ExpertEpisode(
            scenario=int(n), base=sc.maps[env], gates=sc.gates[env].astype(np.int64), start=int(sc.scen_start[n]),
            goal=int(sc.scen_goal[n]), positions=positions, move_gate=before, success=bool(out.success[i]),
            steps=L, final_gate=int(after[-1]) if L else 0,
        ))
    return episodes


def choose_episode(sc, scenario: int | None = None, exact_expert: bool = False, agent=None) -> ExpertEpisode:
    """The given scenario, else the first (of the first MAX_CANDIDATES) whose expert succeeds after a swap."""
    if sc.gates is None or sc.scen_swaps is None:
        raise TransnetError(f"scenario set of domain {sc.meta.get('domain')!r} has no gates: expected a "
                            f"dynamic-maze set (keys 'gates', 'scen_swaps')")
    n = sc.num_scenarios
    if scenario is not None:
        if not 0 <= scenario < n:
            raise TransnetError(f"--scenario {scenario} out of range 0..{n - 1}")
        return expert_episodes(sc, np.array([scenario]), exact_expert, agent)[0]
    episodes = expert_episodes(sc, np.arange(min(n, MAX_CANDIDATES)), exact_expert, agent)
    for wanted in (lambda e: e.success and len(e.swap_steps) > 0, lambda e: e.success, lambda e: True):
        for e in episodes:
            if wanted(e):
                return e
    raise TransnetError("scenario set holds no scenarios")


def _segments(positions: np.ndarray, W: int, jitter: float = 0.0) -> np.ndarray:
    """(L, 2, 2) line segments (x = column, y = row) between consecutive positions."""
    r, c = positions // W, positions % W
    xy = np.stack([c, r], axis=1).astype(float) + jitter
    return np.stack([xy[:-1], xy[1:]], axis=1)


def _runs(steps: np.ndarray) -> str:
    """[1, 2, 3, 7, 8] -> '1-3, 7-8'."""
    breaks = np.flatnonzero(np.diff(steps) > 1)
    firsts, lasts = np.r_[steps[0], steps[breaks + 1]], np.r_[steps[breaks], steps[-1]]
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in zip(firsts, lasts))


def dynmaze_figure(ep: ExpertEpisode, domain: str = "dynmaze_v2"):
    H, W = ep.base.shape
    fig = new_figure(8.2, 4.4)
    axes = fig.subplots(1, 2)
    segs = _segments(ep.positions, W)
    moving = np.any(segs[:, 0] != segs[:, 1], axis=1)  # stays and blocked moves draw nothing
    t = np.arange(len(segs))
    lines = None
    for g, ax in enumerate(axes):
        draw_grid(ax, grid_codes(ep.base, open_gate=int(ep.gates[g]), closed_gate=int(ep.gates[1 - g])))
        other = moving & (ep.move_gate != g)
        here = moving & (ep.move_gate == g)
        ax.add_collection(LineCollection(segs[other], colors="#a0a0a0", linewidths=1.2, linestyles="--", zorder=3))
        lines = LineCollection(segs[here], cmap="viridis", linewidths=2.6, zorder=4, capstyle="round")
        lines.set_array(t[here])
        lines.set_clim(0, max(1, len(segs) - 1))
        ax.add_collection(lines)
        for s in ep.swap_steps:  # where the agent stood when the gate swapped
            cell = ep.positions[s + 1]
            ax.scatter([cell % W], [cell // W], s=140, marker="o", facecolor="none", edgecolor="#ff7f0e",
                       linewidth=1.8, zorder=6, label="swap" if s == ep.swap_steps[0] else None)
        draw_start_goal(ax, ep.start, ep.goal, W)
        for k, name in enumerate(GATE_NAMES):
            cell = int(ep.gates[k])
            ax.text(cell % W, cell // W, name, ha="center", va="center", fontsize=9, fontweight="bold",
                    color="black" if k == g else "white", zorder=7)
        span = f"moves at t = {_runs(t[here])}" if here.any() else "no moves"
        ax.set_title(f"gate {GATE_NAMES[g]} open, {GATE_NAMES[1 - g]} closed ({span})", fontsize=9)
    handles, _ = axes[0].get_legend_handles_labels()
    handles += [Patch(facecolor=GRID_CMAP(2), label="open gate"), Patch(facecolor=GRID_CMAP(3), label="closed gate"),
                Line2D([], [], color="#a0a0a0", ls="--", label="moves in the other gate state")]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    fig.colorbar(lines, ax=list(axes), shrink=0.8, label="step t")
    swaps = ", ".join(str(int(s)) for s in ep.swap_steps) or "none"
    outcome = "success" if ep.success else "failure"
    fig.suptitle(f"{domain}, scenario {ep.scenario}: expert {outcome} in {ep.steps} steps; gate swaps after "
                 f"t = {swaps}", fontsize=10)
    return fig


def plot_dynmaze(scenarios: str | Path, out: str | Path, scenario: int | None = None, exact_expert: bool = False,
                 pdf: bool = False, agent=None) -> list[Path]:
    """Draw one scenario of the set (``choose_episode``); ``agent`` replaces the expert (tests)."""
    from transnet.data.format import read_scenarios

    sc = read_scenarios(scenarios)
    ep = choose_episode(sc, scenario, exact_expert, agent)
    return save_figure(dynmaze_figure(ep, str(sc.meta.get("domain", "dynamic maze"))), out, pdf=pdf)
