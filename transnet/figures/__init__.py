"""Figures: learned kernels (``kernels``), learning curves (``curves``), the dynamic-maze illustration
(``dynmaze``), realistic maps with trajectories (``maps``); shared drawing in ``style``; CLI in ``cli``."""
