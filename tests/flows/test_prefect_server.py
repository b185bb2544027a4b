"""The command's own start of Prefect's temporary server (``flows.prefect_server``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from flows.prefect_server import prefect_configures_server
from tests.captures import write_test_r3d


def _home(tmp_path: Path, profiles: str | None = None) -> dict[str, str]:
    home = tmp_path / "prefect-home"
    home.mkdir(exist_ok=True)
    if profiles is not None:
        (home / "profiles.toml").write_text(profiles)
    return {"PREFECT_HOME": str(home)}


def test_nothing_configured_means_a_temporary_server(tmp_path):
    assert not prefect_configures_server(_home(tmp_path), cwd=tmp_path)
    profiles = 'active = "local"\n[profiles.local]\nPREFECT_LOGGING_LEVEL = "DEBUG"\n'
    assert not prefect_configures_server(_home(tmp_path, profiles), cwd=tmp_path)
    (tmp_path / "pyproject.toml").write_text('[project]\nname = "x"\n[tool.pytest.ini_options]\n')
    assert not prefect_configures_server(_home(tmp_path), cwd=tmp_path)


def test_a_configured_api_or_a_settings_file_leaves_prefect_to_itself(tmp_path):
    assert prefect_configures_server({**_home(tmp_path), "PREFECT_API_URL": "http://127.0.0.1:4200/api"}, cwd=tmp_path)
    assert prefect_configures_server({**_home(tmp_path), "PREFECT_SERVER_ALLOW_EPHEMERAL_MODE": "false"}, cwd=tmp_path)
    server_profile = 'active = "served"\n[profiles.served]\nPREFECT_API_URL = "http://10.0.0.2:4200/api"\n[profiles.other]\n'
    assert prefect_configures_server(_home(tmp_path, server_profile), cwd=tmp_path)
    # the profile chosen by PREFECT_PROFILE, not the file's active one
    assert not prefect_configures_server({**_home(tmp_path, server_profile), "PREFECT_PROFILE": "other"}, cwd=tmp_path)
    assert prefect_configures_server(_home(tmp_path, "active = [unclosed"), cwd=tmp_path)  # unreadable: unknown
    for name, text in (("prefect.toml", "[api]\n"), (".env", "X=1\n"), ("pyproject.toml", "[tool.prefect]\nlogging.level = 'INFO'\n")):
        folder = tmp_path / name.strip(".")
        folder.mkdir()
        (folder / name).write_text(text)
        assert prefect_configures_server(_home(tmp_path), cwd=folder), name


def _servers_of(home: str) -> list[int]:
    """Pids of live temporary-server processes whose PREFECT_HOME is ``home``."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            cmdline = (proc / "cmdline").read_bytes()
            environ = (proc / "environ").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue
        if b"prefect.server.api.server:create_app" in cmdline and f"PREFECT_HOME={home}".encode() in environ:
            found.append(int(proc.name))
    return found


def test_a_command_without_a_server_starts_one_and_stops_it(tmp_path):
    """As a user runs it: no PREFECT_API_URL anywhere, so the command starts the temporary server, runs its
    flow against it and leaves no server process behind."""
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"} | _home(tmp_path) | {"PICKSCAN_PROGRESS": "0"}
    scan = write_test_r3d(tmp_path / "a.r3d", num_frames=4)
    out = tmp_path / "scan.zarr"
    done = subprocess.run([sys.executable, "-m", "flows.cli", "ingest", scan, "--out", out, "--json"], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert done.returncode == 0, done.stderr
    assert (out / "zarr.json").is_file()
    assert (tmp_path / "prefect-home" / "prefect.db").is_file()  # the flow ran against a server of that home
    assert _servers_of(env["PREFECT_HOME"]) == []
