"""Realistic maps: the ingested grid with a few scenarios' start and goal and each agent's trajectory.

Inputs: an ingested grid (``.npz`` with key ``grid`` (H, W) uint8, from ``ingest-map``) and/or a scenario set
on that map (``generate --domain map_d|map_s --map GRID.npz``). Each agent (a network checkpoint, or the
expert) is rolled out with ``record=True`` on the chosen scenarios with their stored seeds, exactly as in
evaluation, so the drawn trajectories are the evaluated episodes. One panel per scenario; each agent's path is
drawn in its colour, shifted by a fraction of a cell so that paths along the same corridor stay visible.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transnet.errors import TransnetError
from transnet.figures.style import colour_of, draw_grid, draw_start_goal, grid_codes, name_of, new_figure, save_figure

PANEL_WIDTH = 8.0  # inches; the height follows the map's aspect ratio


@dataclass
class Trajectory:
    label: str  # legend key: "qmdpnet", "transnet", "expert" or free text
    positions: np.ndarray  # (L + 1,) linear cells: where a_0 .. a_{L-1} were taken, then the final cell
    success: bool
    steps: int
    collisions: int


def load_grid(path: str | Path) -> np.ndarray:
    from transnet.io import load_npz

    grid = load_npz(path, required=["grid"])["grid"]
    if grid.ndim != 2:
        raise TransnetError(f"{path}: key 'grid' has shape {grid.shape}; expected (H, W)")
    return (np.asarray(grid) != 0).astype(np.uint8)


def record(agent, sc, rows: np.ndarray, label: str, progress: bool = False) -> list[Trajectory]:
    """Roll ``agent`` out on scenarios ``rows`` of ``sc`` (one batch, stored seeds) and keep the paths."""
    from tqdm import tqdm

    from transnet.domains.sim import rollout
    from transnet.evaluation.evaluate import build_sim

    sim, _ = build_sim(sc, 1, rows)
    with tqdm(total=sim.limit, desc=f"rollout {label}", unit="step", leave=False, disable=not progress) as bar:
        out = rollout(agent, sim, record=True, progress=lambda t: bar.update(1))
    return [Trajectory(label, np.r_[out.states[i, :out.steps[i]], sim.state[i]].astype(np.int64),
                       bool(out.success[i]), int(out.steps[i]), int(out.collisions[i])) for i in range(len(rows))]


def network_agent(checkpoint: str | Path, sc, k: int | None, device: str):
    from transnet.evaluation.agents import NetworkAgent, load_checkpoint, resolve_device
    from transnet.evaluation.evaluate import k_iterations

    net, _ = load_checkpoint(checkpoint)
    return NetworkAgent(net, k=k_iterations(sc, k), device=resolve_device(device))


def maps_figure(grid: np.ndarray, scenarios: list[tuple[int, int, int]], trajectories: list[list[Trajectory]],
                title: str = ""):
    """grid (H, W); scenarios [(index, start, goal)]; trajectories[i] = the agents' paths on scenario i."""
    H, W = grid.shape
    n = max(1, len(scenarios))
    panel_h = float(np.clip(PANEL_WIDTH * H / W, 1.5, 9.0)) + 0.45
    fig = new_figure(PANEL_WIDTH + 0.4, panel_h * n + (0.35 if title else 0.0))
    axes = fig.subplots(n, 1, squeeze=False)[:, 0]
    codes = grid_codes(grid)
    fine = max(H, W) <= 40  # cell lines only where cells are big enough to see
    size = 80.0 if fine else 45.0
    if not scenarios:
        draw_grid(axes[0], codes, cell_lines=fine)
        axes[0].set_title(f"{H} x {W} cells, {int((grid == 0).sum())} free", fontsize=9)
    for ax, (index, start, goal), paths in zip(axes, scenarios, trajectories or [[]] * len(scenarios)):
        draw_grid(ax, codes, cell_lines=fine)
        shifts = np.linspace(-0.22, 0.22, len(paths)) if len(paths) > 1 else [0.0]
        for j, (traj, shift) in enumerate(zip(paths, shifts)):
            r, c = traj.positions // W, traj.positions % W
            outcome = "reached goal" if traj.success else "failed"
            ax.plot(c + shift, r + shift, color=colour_of(traj.label, j), lw=1.3, alpha=0.9, zorder=4,
                    label=f"{name_of(traj.label)}: {outcome}, {traj.steps} steps, {traj.collisions} collisions")
        draw_start_goal(ax, start, goal, W, size=size)
        ax.set_title(f"scenario {index}", fontsize=9)
        ax.legend(loc="best", fontsize=6.5, framealpha=0.85)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def plot_maps(out: str | Path, scenarios: str | Path | None = None, grid: str | Path | None = None,
              agents: list[tuple[str, str]] = (), expert: bool = False, exact_expert: bool = False,
              indices: list[int] | None = None, count: int = 3, k: int | None = None, device: str = "cpu",
              title: str = "", pdf: bool = False, progress: bool = True) -> list[Path]:
    """See the module docstring; ``agents`` = [(label, checkpoint)]."""
    from transnet.data.format import read_scenarios

    if scenarios is None:
        if grid is None:
            raise TransnetError("maps: give --grid and/or --scenarios")
        if agents or expert:
            raise TransnetError("maps: agents need --scenarios to roll out on")
        return save_figure(maps_figure(load_grid(grid), [], [], title), out, pdf=pdf)
    sc = read_scenarios(scenarios)
    n = sc.num_scenarios
    rows = np.arange(min(count, n)) if indices is None else np.asarray(indices, dtype=np.int64)
    if len(rows) == 0:
        raise TransnetError(f"{scenarios}: no scenarios to draw")
    if rows.min() < 0 or rows.max() >= n:
        raise TransnetError(f"--scenario-index out of range 0..{n - 1}")
    envs = sc.scen_env[rows]
    if len(set(envs.tolist())) != 1:
        raise TransnetError(f"{scenarios}: the chosen scenarios lie on different maps {sorted(set(envs.tolist()))}")
    the_map = (sc.maps[int(envs[0])] != 0).astype(np.uint8)
    if grid is not None:
        given = load_grid(grid)
        if given.shape != the_map.shape or not np.array_equal(given, the_map):
            raise TransnetError(f"{grid}: grid {given.shape} differs from the map of {scenarios} {the_map.shape}")
    runs: list[list[Trajectory]] = []
    for label, checkpoint in agents:
        runs.append(record(network_agent(checkpoint, sc, k, device), sc, rows, label, progress))
    if expert:
        from transnet.evaluation.agents import make_expert

        runs.append(record(make_expert(sc, exact_expert=exact_expert), sc, rows, "expert", progress))
    per_scenario = [[run[i] for run in runs] for i in range(len(rows))]
    shown = [(int(i), int(sc.scen_start[i]), int(sc.scen_goal[i])) for i in rows]
    return save_figure(maps_figure(the_map, shown, per_scenario, title), out, pdf=pdf)
