"""Python workers for the HOT-GP model server (hotgpd), reached over Eclipse Zenoh.

``Client`` talks to one named model (push transitions, fit, rollouts, status), numpy in
and out; ``hotgp.server.Hotgpd`` runs a server as a child process.
"""

from hotgp.client import Client, FitReport, PushResult, Rollout, Status
from hotgp.errors import HotGpError, NoServerError, ServerReplyError
from hotgp.model_env import ModelEnv
from hotgp.rules import RULES, Rule

__all__ = [
    "RULES",
    "Client",
    "FitReport",
    "HotGpError",
    "ModelEnv",
    "NoServerError",
    "PushResult",
    "Rollout",
    "Rule",
    "ServerReplyError",
    "Status",
]
