"""Imitation training (SPEC §5): ``python -m transnet train``; see docs/training.md.

config (TrainConfig) · data (dataset view, split) · streams (BPTT streams) · optim (TF1 RMSProp)
· schedule (patience / decay / stop) · checkpoint (files) · trainer (the resumable loop) · cli.
"""
