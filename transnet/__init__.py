"""transnet-repro: QMDP-Net and TransNet, their domains, experts, training and evaluation."""

__version__ = "0.1.0"
