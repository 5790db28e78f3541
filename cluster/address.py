"""Connection helpers: resolve the Jobs API address, find the auth token, and check
quickly (seconds, not a hang) that a Ray dashboard answers there.

Token authentication is on by default in Ray 2.52+; :func:`resolve_token` looks where Ray
itself looks, after an explicit token or token file.

Example:
    >>> resolve_address("127.0.0.1:8265")
    'http://127.0.0.1:8265'
    >>> resolve_address("ray://head.example:10001")
    'http://head.example:8265'
    >>> auth_headers("abc")
    {'Authorization': 'Bearer abc'}
"""

from __future__ import annotations

import json
import os
import socket
import time
import urllib.error
import urllib.request
from pathlib import Path
from urllib.parse import urlsplit

from umvs.errors import ConfigError, UMVSError

#: Ray's default dashboard port, which serves the Jobs API.
DEFAULT_DASHBOARD_PORT = 8265
#: Connect/answer limit of :func:`check_address`: long enough for a busy head across a
#: network, short enough that a dead address fails while the user still waits.
DEFAULT_TIMEOUT_S = 5.0
#: Environment variables of Ray's own token lookup, in Ray's order of precedence.
TOKEN_ENV = "RAY_AUTH_TOKEN"
TOKEN_PATH_ENV = "RAY_AUTH_TOKEN_PATH"
AUTH_MODE_ENV = "RAY_AUTH_MODE"
#: Where ``ray get-auth-token --generate`` keeps the token.
DEFAULT_TOKEN_FILE = Path("~/.ray/auth_token")
#: Endpoint every Ray dashboard answers with its version (behind the token, if any).
VERSION_ENDPOINT = "/api/version"

_SCHEMES = ("http", "https", "ray")


class ClusterUnreachableError(UMVSError, ConnectionError):
    """Nothing answers at a cluster address, or what answers is not a Ray Jobs API."""

    def __init__(self, address: str, expected: str, reason: str):
        self.address = address
        self.expected = expected
        self.reason = reason
        super().__init__(f"{address}: expected {expected}; {reason}")

    def __reduce__(self):
        return (type(self), (self.address, self.expected, self.reason))


class ClusterAuthError(UMVSError, PermissionError):
    """The cluster answers but refuses this client's token (missing or wrong)."""

    def __init__(self, address: str, reason: str):
        self.address = address
        self.reason = reason
        super().__init__(f"{address}: {reason}")

    def __reduce__(self):
        return (type(self), (self.address, self.reason))


def resolve_address(address: str | None) -> str:
    """The Jobs API URL (``http(s)://host:port``, no trailing slash) of ``address``.

    Args:
        address: ``http(s)://host[:port]``, ``host:port``, ``host``, or
            ``ray://host[:port]`` (its host's dashboard port is meant). ``None`` or
            ``"auto"``: this machine's default, ``http://127.0.0.1:8265``.

    Raises:
        ConfigError: the address has an unknown scheme, no host, or a bad port.

    Example:
        >>> resolve_address("https://head:443/")
        'https://head:443'
        >>> resolve_address("head")
        'http://head:8265'
    """
    text = "127.0.0.1" if address is None or address.strip() in ("", "auto") else address.strip()
    if "://" not in text:
        text = "http://" + text
    parts = urlsplit(text)
    scheme = parts.scheme.lower()
    if scheme not in _SCHEMES:
        raise ConfigError("address", "an http://, https:// or ray:// address of the head node", address)
    if not parts.hostname:
        raise ConfigError("address", "a host name or IP address (e.g. http://127.0.0.1:8265)", address)
    if parts.path not in ("", "/") or parts.query:
        raise ConfigError("address", "host and port only, no path (the Jobs API is at the dashboard's root)", address)
    try:
        port = parts.port
    except ValueError:
        raise ConfigError("address", "a port number between 1 and 65535", address) from None
    if scheme == "ray":
        # A Ray Client address names the head; the Jobs API is its dashboard's HTTP port.
        scheme, port = "http", DEFAULT_DASHBOARD_PORT
    host = f"[{parts.hostname}]" if ":" in parts.hostname else parts.hostname
    return f"{scheme}://{host}:{port or DEFAULT_DASHBOARD_PORT}"


def resolve_token(token: str | None = None, token_file: str | os.PathLike | None = None) -> str | None:
    """The auth token to send, or ``None`` where there is none.

    Looks at, in order: ``token``; ``token_file``; then Ray's own sources
    (``RAY_AUTH_TOKEN``, the file in ``RAY_AUTH_TOKEN_PATH``, ``~/.ray/auth_token``).
    With ``RAY_AUTH_MODE=disabled`` in the environment and nothing explicit given, no
    token is sent (a cluster without auth rejects requests that carry one).

    Raises:
        ConfigError: ``token_file`` or ``RAY_AUTH_TOKEN_PATH`` names a file that is
            missing or empty.
    """
    if token:
        return token.strip()
    if token_file is not None:
        return _read_token_file(token_file, "token_file")
    if os.environ.get(AUTH_MODE_ENV, "").lower() == "disabled":
        return None
    if os.environ.get(TOKEN_ENV, "").strip():
        return os.environ[TOKEN_ENV].strip()
    if os.environ.get(TOKEN_PATH_ENV):
        return _read_token_file(os.environ[TOKEN_PATH_ENV], TOKEN_PATH_ENV)
    default = DEFAULT_TOKEN_FILE.expanduser()
    return _read_token_file(default, str(DEFAULT_TOKEN_FILE)) if default.is_file() else None


def auth_headers(token: str | None) -> dict[str, str]:
    """The HTTP header that carries ``token`` (empty without a token)."""
    return {"Authorization": f"Bearer {token}"} if token else {}


def check_address(address: str | None, timeout_s: float = DEFAULT_TIMEOUT_S, *, token: str | None = None, probe_http: bool = True) -> dict:
    """Check that a Ray Jobs API answers at ``address``, within about ``timeout_s``.

    A TCP connect, then (with ``probe_http``) ``GET /api/version``, with ``token``
    only once the server has answered as Ray. ``timeout_s`` bounds the connect and
    each answer.


    Returns:
        ``{"url": resolved URL, "ray_version": str or None, "seconds": float}``.

    Raises:
        ConfigError: the address cannot be parsed.
        ClusterUnreachableError: nothing answers, or not a Ray dashboard.
        ClusterAuthError: the dashboard refuses the token.

    Example:
        >>> import time
        >>> start = time.monotonic()
        >>> try:
        ...     check_address("127.0.0.1:1", timeout_s=2.0)
        ... except ClusterUnreachableError as err:
        ...     print("unreachable in", round(time.monotonic() - start) <= 2, "s")
        unreachable in True s
    """
    url = resolve_address(address)
    parts = urlsplit(url)
    started = time.monotonic()
    expected = "a Ray head node's dashboard serving the Jobs API"
    try:
        with socket.create_connection((parts.hostname, parts.port), timeout=timeout_s):
            pass
    except socket.timeout:
        raise ClusterUnreachableError(
            url, expected, f"no answer to a TCP connect within {timeout_s:g} s (host down, or a firewall drops it)"
        ) from None
    except OSError as exc:
        hint = " (is the head running? Its dashboard needs ray[default] installed on the head)"
        raise ClusterUnreachableError(url, expected, f"cannot connect: {exc.strerror or exc}{hint}") from None
    version = _probe_version(url, expected, timeout_s, token) if probe_http else None
    return {"url": url, "ray_version": version, "seconds": round(time.monotonic() - started, 3)}


def _probe_version(url: str, expected: str, timeout_s: float, token: str | None) -> str:
    """Ask without credentials first; the token goes only to a server that answers as
    a Ray dashboard (its version, or Ray's own refusal of a request without a token)."""
    status, body = _get_version(url, expected, timeout_s, None)
    if status == 401 and _RAY_MISSING_TOKEN in body:
        if token is None:
            raise ClusterAuthError(url, _auth_hint(401, None))
        status, body = _get_version(url, expected, timeout_s, token)
        if status in (401, 403):
            raise ClusterAuthError(url, _auth_hint(status, token))
    if status != 200:
        raise ClusterUnreachableError(url, expected, f"{VERSION_ENDPOINT} answered HTTP {status} (another server on this port?)")
    try:
        return str(json.loads(body)["ray_version"])
    except (ValueError, KeyError, TypeError):
        raise ClusterUnreachableError(
            url, expected, f"{VERSION_ENDPOINT} did not answer with a Ray version (another server on this port?)"
        ) from None


#: What a Ray dashboard with token auth answers to a request without a token.
_RAY_MISSING_TOKEN = b"Missing authentication token"


def _get_version(url: str, expected: str, timeout_s: float, token: str | None) -> tuple[int, bytes]:
    request = urllib.request.Request(url + VERSION_ENDPOINT, headers=auth_headers(token))
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            return response.status, response.read(64 * 1024)
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read(4096)
    except (socket.timeout, TimeoutError):
        raise ClusterUnreachableError(
            url, expected, f"the port accepts connections but gave no HTTP answer within {timeout_s:g} s"
        ) from None
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise ClusterUnreachableError(url, expected, f"the HTTP request failed: {reason}") from None


def _auth_hint(status: int, token: str | None) -> str:
    if token is None:
        what = "the cluster requires an auth token and this client has none"
    elif status == 403:
        what = "the cluster refused this client's auth token (a different cluster's token?)"
    else:
        what = (
            "the cluster refused the request's auth token (a cluster without token auth rejects any token: set RAY_AUTH_MODE=disabled here)"
        )
    return (
        f"{what}. Run `ray get-auth-token` on the head node and pass the token file "
        f"(--token-file), or put it in ~/.ray/auth_token or a file that {TOKEN_PATH_ENV} names"
    )


def _read_token_file(path: str | os.PathLike, field: str) -> str:
    file = Path(path).expanduser()
    try:
        token = file.read_text().strip()
    except OSError as exc:
        raise ConfigError(field, "a readable file holding the cluster's auth token", f"{file} ({exc.strerror or exc})") from None
    if not token:
        raise ConfigError(field, "a file holding the cluster's auth token", f"{file} (empty)")
    return token


__all__ = [
    "ClusterUnreachableError",
    "ClusterAuthError",
    "resolve_address",
    "resolve_token",
    "auth_headers",
    "check_address",
    "DEFAULT_DASHBOARD_PORT",
    "DEFAULT_TIMEOUT_S",
]
