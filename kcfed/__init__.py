"""kcfed: federated learning over Eclipse Zenoh, with KCFed for robot fault diagnosis."""

__version__ = "0.1.0"
