"""A small RWS 1.0 client (IRC5, RobotWare 6): digest auth, one reused session, logout on close.

Written for the driver rather than wrapping abb-robot-client because that package sets no request
timeouts (an unreachable controller blocks for the OS TCP timeout), raises bare Exceptions for
non-JSON errors, and is only a development dependency here. `RwsClient` is the interface the driver
uses; an RWS 2.0 (RobotWare 7: HTTPS, basic auth, hal+json v2.0, path-style actions) client would
implement the same methods.
"""

from __future__ import annotations

import logging
from typing import Any, Protocol

import numpy as np
import requests
from requests.auth import HTTPDigestAuth

from drivers.abb import rapid_data as rd
from drivers.robot import ConnectionFailed, RobotError
from protocol.pose import Pose

log = logging.getLogger(__name__)


class RwsError(RobotError):
    """The controller answered an RWS request with an error."""

    def __init__(self, message: str, status: int = 0, code: int = 0):
        super().__init__(message)
        self.status, self.code = status, code


class RwsClient(Protocol):
    """The RWS calls the ABB driver needs (same for RWS 1.0 and 2.0)."""

    def login(self) -> None: ...
    def close(self) -> None: ...
    def ctrlstate(self) -> str: ...
    def opmode(self) -> str: ...
    def execution(self) -> str: ...
    def start(self) -> None: ...
    def stop(self) -> None: ...
    def resetpp(self) -> None: ...
    def get_variable(self, name: str) -> str: ...
    def set_variable(self, name: str, literal: str) -> None: ...
    def get_signal(self, signal: str) -> float: ...
    def set_signal(self, signal: str, value: float) -> None: ...
    def robtarget(self) -> Pose: ...
    def jointtarget_deg(self) -> np.ndarray: ...


class Rws1Client:
    """RWS 1.0 over HTTP with digest auth. `signal` paths are `network/unit/name`."""

    def __init__(
        self,
        host: str,
        port: int,
        username: str,
        password: str,
        task: str = "T_ROB1",
        mechunit: str = "ROB_1",
        timeout_s: float = 5.0,
    ):
        self._base = f"http://{host}:{port}"
        self._task, self._mechunit, self._timeout_s = task, mechunit, timeout_s
        self._session = requests.Session()
        self._session.auth = HTTPDigestAuth(username, password)

    def _request(self, method: str, path: str, data: dict[str, str] | None = None) -> Any:
        url = f"{self._base}/{path}{'&' if '?' in path else '?'}json=1"
        try:
            res = self._session.request(method, url, data=data, timeout=self._timeout_s)
        except requests.ConnectionError as err:
            raise ConnectionFailed(f"cannot reach the controller at {self._base}: {err}") from None
        except requests.Timeout:
            raise ConnectionFailed(
                f"the controller at {self._base} did not answer within {self._timeout_s} s"
            ) from None
        if res.status_code == 401:
            raise ConnectionFailed(
                f"the controller at {self._base} rejected the login (wrong user name or password)"
            )
        if res.status_code == 204:
            return None
        body: Any = None
        if res.headers.get("Content-Type", "").startswith("application/json") and res.content:
            body = res.json()
        if res.status_code >= 400:
            status = (body or {}).get("_embedded", {}).get("status", {})
            msg = status.get("msg") or res.reason
            if res.status_code == 503:
                raise RwsError(f"controller busy (503): {msg}", 503, status.get("code", 0))
            raise RwsError(
                f"RWS {method} /{path} failed ({res.status_code}): {msg}",
                res.status_code,
                status.get("code", 0),
            )
        return body

    def _state(self, path: str) -> dict[str, str]:
        body = self._request("GET", path)
        return body["_embedded"]["_state"][0]

    def login(self) -> None:
        """Authenticate (the first request runs the digest handshake and gets the session cookies)."""
        self.ctrlstate()
        log.info("RWS: logged in to %s", self._base)

    def close(self) -> None:
        """Log out and drop the session (best effort: the controller may be gone)."""
        try:
            self._request("GET", "logout")
        except RobotError as err:
            log.debug("RWS logout failed: %s", err)
        self._session.close()

    def ctrlstate(self) -> str:
        """motoron, motoroff, guardstop, emergencystop, ..."""
        return self._state("rw/panel/ctrlstate")["ctrlstate"]

    def opmode(self) -> str:
        """AUTO, MANR, MANF, ..."""
        return self._state("rw/panel/opmode")["opmode"]

    def execution(self) -> str:
        """running or stopped."""
        return self._state("rw/rapid/execution")["ctrlexecstate"]

    def start(self) -> None:
        """Start RAPID execution from the current program pointer, cycle forever.

        regain/continue resumes an instruction that a stop interrupted; `resetpp` first to drop it.
        """
        form = {
            "regain": "continue",
            "execmode": "continue",
            "cycle": "forever",
            "condition": "none",
            "stopatbp": "disabled",
            "alltaskbytsp": "false",
        }
        self._request("POST", "rw/rapid/execution?action=start", form)

    def stop(self) -> None:
        """Stop RAPID execution (the robot stops on its path)."""
        self._request("POST", "rw/rapid/execution?action=stop", {"stopmode": "stop"})

    def resetpp(self) -> None:
        """Set the program pointer to main (RAPID must be stopped): a stopped instruction is dropped."""
        self._request("POST", "rw/rapid/execution?action=resetpp")

    def get_variable(self, name: str) -> str:
        """A PERS value of the task, as a RAPID literal."""
        return self._state(f"rw/rapid/symbol/data/RAPID/{self._task}/{name}")["value"]

    def set_variable(self, name: str, literal: str) -> None:
        """Write a PERS value of the task."""
        self._request(
            "POST", f"rw/rapid/symbol/data/RAPID/{self._task}/{name}?action=set", {"value": literal}
        )

    def get_signal(self, signal: str) -> float:
        """An I/O signal's value."""
        return float(self._state(f"rw/iosystem/signals/{signal}")["lvalue"])

    def set_signal(self, signal: str, value: float) -> None:
        """Set a digital (0/1) or analog signal."""
        self._request("POST", f"rw/iosystem/signals/{signal}?action=set", {"lvalue": f"{value:g}"})

    def robtarget(self) -> Pose:
        """tool0 in the base frame."""
        s = self._state(
            f"rw/motionsystem/mechunits/{self._mechunit}/robtarget?tool=tool0&wobj=wobj0&coordinate=Base"
        )
        return rd.parse_robtarget(
            f"[[{s['x']},{s['y']},{s['z']}],[{s['q1']},{s['q2']},{s['q3']},{s['q4']}],"
            f"[{s['cf1']},{s['cf4']},{s['cf6']},{s['cfx']}]]"
        )[0]

    def jointtarget_deg(self) -> np.ndarray:
        """The six axes in degrees."""
        s = self._state(f"rw/motionsystem/mechunits/{self._mechunit}/jointtarget")
        return np.array([float(s[f"rax_{i}"]) for i in range(1, 7)])
