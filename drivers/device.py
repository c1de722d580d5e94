"""What every driver shares: an idempotent connect/close life cycle and the context manager."""

from __future__ import annotations

import abc
import logging
import warnings
from types import TracebackType
from typing import Any, Generic, TypeVar

from robcal.errors import ConnectionLostError

log = logging.getLogger(__name__)

IdentityT = TypeVar("IdentityT")


class Device(abc.ABC, Generic[IdentityT]):
    """Template: :meth:`connect` and :meth:`close` do the bookkeeping, a driver implements
    ``_connect_internal`` (returning its identity, for provenance) and ``_close_internal``.
    ``close`` may be called any number of times; a device garbage-collected while open warns."""

    #: "tracker" or "robot", for messages
    device_kind = "device"

    def __init__(self) -> None:
        self._open = False

    @property
    def device_name(self) -> str:
        return type(self).__name__

    def connect(self) -> IdentityT:
        """Open the link and identify the device. Idempotent."""
        if not self._open:
            ident = self._connect_internal()
            self._identity = ident
            self._open = True
            log.info("%s connected: %s", self.device_kind, ident)
        return self._identity

    def close(self) -> None:
        """Release the link. Safe to call any number of times."""
        if self._open:
            self._open = False
            self._close_internal()

    def __enter__(self: Any) -> Any:
        self.connect()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_open", False):
            warnings.warn(f"{type(self).__name__} garbage-collected while open", ResourceWarning,
                          stacklevel=1)

    def _require_open(self) -> None:
        if not self._open:
            raise ConnectionLostError(f"{self.device_name} {self.device_kind} is not connected "
                                      "(call connect())")

    @property
    def identity(self) -> IdentityT:
        self._require_open()
        return self._identity

    @abc.abstractmethod
    def _connect_internal(self) -> IdentityT: ...

    @abc.abstractmethod
    def _close_internal(self) -> None: ...
