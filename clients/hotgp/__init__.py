"""Python workers for the HOT-GP model server (hotgpd), reached over Eclipse Zenoh.

``Client`` talks to one named model (push transitions, fit, rollouts, status, delete),
numpy in and out; ``list_models`` lists what a server stores; ``hotgp.server.Hotgpd`` runs a server as a child process.
"""

from hotgp.client import Client, FitReport, ModelInfo, PushResult, Rollout, Status, list_models
from hotgp.errors import HotGpError, NoServerError, ServerReplyError
from hotgp.model_env import ModelEnv
from hotgp.rules import RULES, Rule

__all__ = [
    "RULES",
    "Client",
    "FitReport",
    "HotGpError",
    "ModelEnv",
    "ModelInfo",
    "NoServerError",
    "PushResult",
    "Rollout",
    "Rule",
    "ServerReplyError",
    "Status",
    "list_models",
]
