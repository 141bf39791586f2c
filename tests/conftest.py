"""Shared fixtures: one tiny synthetic dataset per test session, and an isolated cache."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
from cli_runner import OWN_PROCESS_FLAGS, CliResult, cli_command, fresh_torch, run_in_process
from hypothesis import settings

# Property tests draw the same examples on every run (a CI failure is then reproducible, and a run
# never fails on an example no run before it drew); their per-test settings add to this profile.
settings.register_profile("groundret", derandomize=True, database=None)
settings.load_profile("groundret")


FRESH_TORCH_THREADS = pytest.StashKey[int]()


def pytest_sessionstart(session) -> None:
    """Torch's intra-op threads in a new interpreter, read before any test changes them."""
    import torch

    session.config.stash[FRESH_TORCH_THREADS] = torch.get_num_threads()


@pytest.fixture(scope="session")
def torch_threads(request) -> int:
    return request.config.stash[FRESH_TORCH_THREADS]


@pytest.fixture(autouse=True)
def _fresh_torch(torch_threads):
    """Each test starts, and leaves, torch as a new process has it (a test that trains with one
    thread, or deterministic algorithms, does not slow or change the tests after it)."""
    fresh_torch(torch_threads)
    yield
    fresh_torch(torch_threads)


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Caches go to a per-session temporary folder, never to the user's home, and are not pruned
    by how full this machine's disk is (the tests of pruning set their own limit)."""
    root = tmp_path_factory.getbasetemp() / "cache"
    monkeypatch.setenv("GROUNDRET_CACHE", str(root))
    monkeypatch.setenv("GROUNDRET_CACHE_MAX_GB", "1000")
    yield


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """A `tiny` preset dataset with all six textures (read-only by convention: copy to modify)."""
    from groundret.data.synth.generate import generate

    out = tmp_path_factory.mktemp("tiny") / "data"
    generate(out, preset="tiny", seed=0)
    return out


@pytest.fixture(scope="session")
def smallcnn_model(tiny_data, tmp_path_factory) -> Path:
    """An image-CNN checkpoint (the small test backbone) trained briefly on ``tiny``'s concrete
    and wood: the kind of model a user's ``--backbone resnet50`` run gives, in seconds."""
    from groundret.training.cnn import main

    out = tmp_path_factory.mktemp("smallcnn") / "smallcnn.pt"
    main({"backbone": "smallcnn", "textures": ["concrete", "wood"], "input_size": [64, 48], "batch_size": 16,
          "steps": 30, "val_every": 10, "threads": 1}, tiny_data, out)
    return out


@pytest.fixture
def tiny_copy(tiny_data, tmp_path) -> Path:
    """A private, writable copy of the tiny dataset for tests that damage it."""
    import shutil

    dst = tmp_path / "data"
    shutil.copytree(tiny_data, dst)
    return dst


@pytest.fixture
def run_cli(torch_threads):
    """Run ``groundret``/``groundviz`` as a user would: the console script's entry point with its
    exit status, stdout and stderr. In this process by default (a new interpreter would pay the
    import of torch again, seconds a call); ``process=True``, or an engine flag such as ``--ray``,
    runs it in a subprocess instead."""
    import subprocess

    def run(prog: str, *args, timeout: float = 300, process: bool = False, env: dict | None = None, **kwargs) -> CliResult:
        if not process and not kwargs and not any(str(a) in OWN_PROCESS_FLAGS for a in args):
            return run_in_process(prog, *args, env=env, torch_threads=torch_threads)
        proc = subprocess.run(cli_command(prog, *args), capture_output=True, text=True,
                              timeout=timeout, env={**os.environ, **(env or {})}, **kwargs)
        return CliResult(proc.returncode, proc.stdout, proc.stderr)

    return run


@pytest.fixture
def sigkill_cli_when():
    """Start ``groundret ARGS`` and SIGKILL it as soon as ``ready()`` holds while it still runs."""
    import signal
    import subprocess
    import time

    def run(args, ready, timeout: float = 300) -> None:
        proc = subprocess.Popen(cli_command("groundret", *args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and proc.poll() is None and not ready():
                time.sleep(0.05)
            assert proc.poll() is None, "the command finished before it could be killed; make the run longer"
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(30)
        finally:
            if proc.poll() is None:
                proc.kill()

    return run


class Stopped:
    """A command stopped by a signal: its exit status and everything it printed on stderr."""

    def __init__(self, code: int, stderr: str) -> None:
        self.code = code
        self.stderr = stderr

    def assert_interrupted(self, *fragments: str) -> str:
        """Ctrl-C's contract: exit status 130, the last stderr line says so, no traceback."""
        lines = [ln for ln in self.stderr.splitlines() if ln.strip()]
        assert self.code == 130, (self.code, self.stderr)
        assert "Traceback" not in self.stderr and "Exception ignored" not in self.stderr, self.stderr
        assert lines and "interrupted" in lines[-1], self.stderr
        for fragment in fragments:
            assert fragment in lines[-1], (fragment, lines[-1])
        return lines[-1]


@pytest.fixture
def stop_cli_when():
    """Start ``prog ARGS`` in its own process group; once ``ready(stderr_lines)`` holds while it
    still runs, send ``sig`` to the whole group (as a terminal's Ctrl-C does) and wait for it.

    ``ready`` is polled every 20 ms with the stderr lines printed so far: a kill point chosen
    by progress (lines printed, files appearing), never by a sleep.
    """
    import signal
    import subprocess
    import threading
    import time

    def run(prog: str, args, ready, sig: int = signal.SIGKILL, timeout: float = 300, env: dict | None = None) -> Stopped:
        # A shell's background job (`make test &`) starts with SIGINT ignored, and children keep
        # that: give the command the default Ctrl-C, as a terminal would.
        proc = subprocess.Popen(cli_command(prog, *args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                start_new_session=True, env={**os.environ, **(env or {})},
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        lines: list[str] = []

        def read() -> None:
            for line in proc.stderr:
                lines.append(line)

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and proc.poll() is None and not ready(list(lines)):
                time.sleep(0.02)
            assert proc.poll() is None, "the command finished before it could be stopped; make the run longer:\n" + "".join(lines)
            os.killpg(proc.pid, sig)
            proc.wait(120)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(30)
        reader.join(30)
        return Stopped(proc.returncode, "".join(lines))

    return run


@pytest.fixture
def free_port():
    """A function that returns a TCP port of 127.0.0.1 that is free now."""
    import socket

    def port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    return port


@pytest.fixture(scope="module")
def chromium() -> str:
    """Debian's Chromium for the real-browser tests (``make browser-deps`` is tried once where it is
    missing); still missing, the test is skipped, or fails under CI=true."""
    import subprocess
    from pathlib import Path

    from groundviz.browser import chromium_path

    if chromium_path() is None:
        subprocess.run(["make", "-C", str(Path(__file__).resolve().parents[1]), "browser-deps"], check=False, timeout=900)
    path = chromium_path()
    if path is None:
        message = ("Debian's chromium could not be installed (make browser-deps failed); "
                   "the real-browser checks did not run")
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip("BROWSER TEST SKIPPED: " + message)
    return path


@pytest.fixture(scope="module")
def pipeline_sample(tmp_path_factory) -> dict:
    """A small dataset with retrievals and localization outputs of the whole pipeline (groundviz)."""
    from groundviz.sample import make_pipeline_sample

    return make_pipeline_sample(tmp_path_factory.mktemp("gv_pipeline"))
