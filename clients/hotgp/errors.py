"""Exceptions raised by :class:`hotgp.Client`."""

from __future__ import annotations


class HotGpError(Exception):
    """A typed error reply from hotgpd.

    ``code`` is the ``hotgp.v1.ErrorCode`` name (``"NOT_FITTED"``, ``"DIMENSION"``, ...),
    ``version`` the model version the server answered from (0 = never fitted or unknown).
    """

    def __init__(self, code: str, message: str, version: int = 0) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.version = version


class NoServerError(HotGpError):
    """No reply arrived: nothing answers the key expression, or not within the timeout.

    A Zenoh get that no queryable matches ends with no reply and no error; the client turns
    that silence into this exception (code ``"NO_SERVER"``).
    """

    def __init__(self, message: str) -> None:
        super().__init__("NO_SERVER", message, 0)


class ServerReplyError(HotGpError):
    """A reply that is not a valid response: a Zenoh ``reply_err`` or undecodable bytes.

    Code ``"BAD_REPLY"``.
    """

    def __init__(self, message: str) -> None:
        super().__init__("BAD_REPLY", message, 0)
