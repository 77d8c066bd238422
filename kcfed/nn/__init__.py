"""The fault-diagnosis CNN (KCFed paper, Table 1), parameters by name, training, checkpoints.

No network here; torch is imported by this package (``kcfed.data`` and ``kcfed.protocol`` stay
torch-free).
"""

from kcfed.nn.checkpoint import MODEL_FORMAT, MODEL_VERSION, load_model, save_model
from kcfed.nn.model import FaultCNN, get_arrays, set_arrays
from kcfed.nn.training import evaluate, predict_proba, train_epochs

__all__ = [
    "MODEL_FORMAT",
    "MODEL_VERSION",
    "FaultCNN",
    "evaluate",
    "get_arrays",
    "load_model",
    "predict_proba",
    "save_model",
    "set_arrays",
    "train_epochs",
]
