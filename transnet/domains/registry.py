"""The named domains of the paper (SPEC §1.2). A domain is data, not code: one POMDP, different parameters."""

from __future__ import annotations

from dataclasses import dataclass, replace

from transnet.errors import TransnetError


@dataclass(frozen=True)
class DomainSpec:
    name: str
    generator: str  # "grid" (random grid, §1.3) | "maze" (Prim, §1.4) | "dynmaze" (§1.5) | "map" (given grid, §1.6)
    H: int | None  # None: taken from the map file
    W: int | None
    p_move: float
    p_obs: float
    limit: int | None  # None: 4 (H + W)
    p_obstacle: float = 0.25  # random grids only
    image_variant: str = "plain"  # dynamic mazes: "v1" (no marking) | "v2" (open gate = 2)
    swap_prob: float = 0.0  # per-step swap probability during evaluation (dynamic mazes)
    v2_marking: str = "open"  # V2 image: value 2 on the open gate (paper) | "closed" (LCI's get_map_params)

    def resolved_limit(self, H: int, W: int) -> int:
        return self.limit if self.limit is not None else 4 * (H + W)

    @staticmethod
    def k_iterations(H: int, W: int) -> int:
        """Value-iteration steps of the networks: 3 max(H, W) (SPEC §4.1, §6)."""
        return 3 * max(H, W)


D, S = (1.0, 1.0), (0.8, 0.9)
DOMAINS: dict[str, DomainSpec] = {
    "grid10_d": DomainSpec("grid10_d", "grid", 10, 10, *D, limit=None),
    "grid10_s": DomainSpec("grid10_s", "grid", 10, 10, *S, limit=None),
    "maze9_s": DomainSpec("maze9_s", "maze", 9, 9, *S, limit=None),
    "dynmaze_v1": DomainSpec("dynmaze_v1", "dynmaze", 9, 9, *S, limit=None, image_variant="v1", swap_prob=0.125),
    "dynmaze_v2": DomainSpec("dynmaze_v2", "dynmaze", 9, 9, *S, limit=None, image_variant="v2", swap_prob=0.125),
    "map_d": DomainSpec("map_d", "map", None, None, *D, limit=300),
    "map_s": DomainSpec("map_s", "map", None, None, *S, limit=300),
}


def get_domain(name: str, **overrides) -> DomainSpec:
    """Look up a domain by name; ``overrides`` replace fields (e.g. p_move, p_obs, limit)."""
    if name not in DOMAINS:
        raise TransnetError(f"unknown domain {name!r}; expected one of {sorted(DOMAINS)}")
    spec = DOMAINS[name]
    overrides = {k: v for k, v in overrides.items() if v is not None}
    for key in ("p_move", "p_obs", "p_obstacle", "swap_prob"):
        if key in overrides and not 0.0 <= float(overrides[key]) <= 1.0:
            raise TransnetError(f"--{key.replace('_', '-')} must be a probability in [0, 1], got {overrides[key]}")
    if overrides.get("v2_marking", "open") not in ("open", "closed"):
        raise TransnetError(f"--v2-marking must be 'open' or 'closed', got {overrides['v2_marking']!r}")
    return replace(spec, **overrides) if overrides else spec
