"""Prefect's temporary API server, started by the command itself before it loads the pipeline.

Without an API URL Prefect starts a temporary server the first time a flow needs its API: the command
process first imports Prefect's server module (FastAPI and some hundred pydantic models: 2-4 s on two cores),
then waits while the server's own process imports it again and opens its database (4-7 s), and only then
runs. :func:`prestart` starts that same server process (the command line Prefect uses, with Prefect's
flags for a temporary server) when the command begins, with only the standard library loaded, and points
``PREFECT_API_URL`` at it before Prefect is imported: the server's start-up then runs on the second core
while this process imports the pipeline, and this process never imports the server module.

It is started only where Prefect would start a temporary server too: no ``PREFECT_API_URL`` in the
environment, temporary servers not disabled, and no Prefect settings file that could name a server (the
active profile of ``profiles.toml`` setting ``PREFECT_API_URL``, or a ``prefect.toml``, ``.env`` or
``pyproject.toml`` with ``[tool.prefect]`` in the working folder, where Prefect also reads settings). In
every other case nothing is started and Prefect does what it always does.
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import socket
import subprocess
import sys
import time
import tomllib
import urllib.error
import urllib.request
from pathlib import Path

__all__ = ["EmbeddedServer", "prestart", "prestarted", "prefect_configures_server"]

#: What Prefect's own temporary server is started with (``prefect.server.api.server.SubprocessASGIServer``):
#: no dashboard, the services of an ephemeral server, and the app built once.
_TEMPORARY_SERVER_ENV = {"PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1"}

#: Seconds the server gets to answer its health check; the same setting Prefect reads for its own.
_STARTUP_TIMEOUT_ENV = "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"


def prefect_configures_server(environ: dict[str, str] | None = None, cwd: Path | None = None) -> bool:
    """Whether Prefect could take its API (or its refusal of a temporary server) from somewhere other than a
    temporary server of its own: the environment, the active profile, or a settings file in ``cwd``.

    Conservative: a settings file in the working folder counts whatever it holds (Prefect's reading of
    ``.env`` and ``prefect.toml`` is not repeated here), except a ``pyproject.toml`` without ``[tool.prefect]``.

    Args:
        environ: the environment (default ``os.environ``).
        cwd: the working folder (default the current one).
    """
    env = os.environ if environ is None else environ
    cwd = Path.cwd() if cwd is None else Path(cwd)
    if env.get("PREFECT_API_URL"):
        return True
    if any(_is_false(env.get(name)) for name in ("PREFECT_SERVER_ALLOW_EPHEMERAL_MODE", "PREFECT_SERVER_EPHEMERAL_ENABLED")):
        return True
    if (cwd / "prefect.toml").exists() or (cwd / ".env").exists():
        return True
    pyproject = _read_toml(cwd / "pyproject.toml")
    if pyproject is None or "prefect" in pyproject.get("tool", {}):
        return True
    home = Path(env.get("PREFECT_HOME", Path.home() / ".prefect")).expanduser()
    profiles = _read_toml(Path(env.get("PREFECT_PROFILES_PATH", home / "profiles.toml")).expanduser())
    if profiles is None:
        return True
    profile = profiles.get("profiles", {}).get(env.get("PREFECT_PROFILE") or profiles.get("active", "ephemeral"), {})
    return bool(profile.get("PREFECT_API_URL")) or _is_false(profile.get("PREFECT_SERVER_ALLOW_EPHEMERAL_MODE"))


def _is_false(value: object) -> bool:
    """A setting's value that reads as false (Prefect's boolean parsing of ``0``, ``false``, ``no``, ``off``)."""
    return value is not None and str(value).strip().lower() in ("0", "false", "no", "off")


def _read_toml(path: Path) -> dict | None:
    """The TOML file at ``path`` parsed; ``{}`` when there is none, None when it cannot be read (then what it
    sets is unknown, and Prefect is left to read it)."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None


def _free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now (the kernel's choice)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class EmbeddedServer:
    """One Prefect temporary server process on 127.0.0.1, started at construction, stopped by :meth:`stop`
    (and at interpreter exit)."""

    def __init__(self) -> None:
        spec = importlib.util.find_spec("prefect")
        if spec is None or spec.origin is None:
            raise RuntimeError("Prefect is not installed")
        self.port = _free_port()
        self.api_url = f"http://127.0.0.1:{self.port}/api"
        self._ready = False
        self.process = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--app-dir", str(Path(spec.origin).parent.parent), "--factory", "prefect.server.api.server:create_app",
             "--host", "127.0.0.1", "--port", str(self.port), "--log-level", "error", "--lifespan", "on"],
            env={**os.environ, **_TEMPORARY_SERVER_ENV},
            stdin=subprocess.DEVNULL,
        )
        atexit.register(self.stop)

    def wait_ready(self) -> None:
        """Block until the server answers its health check.

        Raises:
            RuntimeError: the server process ended, or did not answer within
                ``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS`` (default 120 here, see :mod:`flows`).
        """
        if self._ready:
            return
        timeout = float(os.environ.get(_STARTUP_TIMEOUT_ENV, "120"))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            code = self.process.poll()
            if code is not None:
                raise RuntimeError(f"the temporary Prefect server on port {self.port} exited with status {code} before answering")
            try:
                with urllib.request.urlopen(f"{self.api_url}/health", timeout=2) as response:
                    if response.status == 200:
                        self._ready = True
                        return
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            time.sleep(0.05)
        raise RuntimeError(f"the temporary Prefect server on port {self.port} did not answer within {timeout:.0f} s ({_STARTUP_TIMEOUT_ENV})")

    def stop(self) -> None:
        """Terminate the server (killed when it has not ended 5 s later); safe to call twice."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


_prestarted: EmbeddedServer | None = None


def prestart() -> EmbeddedServer | None:
    """Start this process's temporary Prefect server now, unless Prefect may be configured to use another
    (:func:`prefect_configures_server`) or one was started already, and set ``PREFECT_API_URL`` to it. Call
    before Prefect is imported: Prefect reads the variable when it is imported.

    Returns:
        The server started (or started earlier), None when Prefect is left to itself.
    """
    global _prestarted
    if _prestarted is None and not prefect_configures_server() and "prefect" not in sys.modules:
        _prestarted = EmbeddedServer()
        os.environ["PREFECT_API_URL"] = _prestarted.api_url
    return _prestarted


def prestarted() -> EmbeddedServer | None:
    """The server :func:`prestart` started in this process, if any."""
    return _prestarted
