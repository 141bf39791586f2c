"""Running ``groundret`` / ``groundviz`` as a user would, for the tests and the golden run:
``run_in_process`` through the console script's own ``main`` in this interpreter,
``cli_command`` the argv of a new one (for what needs its own process: a signal, a lock held by
another process, an engine with process-wide state)."""
from __future__ import annotations

import os
import sys


class CliResult:
    def __init__(self, code: int, stdout: str, stderr: str) -> None:
        self.code = code
        self.stdout = stdout
        self.stderr = stderr

    def assert_input_error(self, *fragments: str) -> str:
        """Exit 2, exactly one line on stderr (no traceback) containing every fragment."""
        lines = [ln for ln in self.stderr.splitlines() if ln.strip() and "warning:" not in ln]
        assert self.code == 2, (self.code, self.stderr)
        assert len(lines) == 1, self.stderr
        assert "Traceback" not in self.stderr
        for fragment in fragments:
            assert fragment in lines[0], (fragment, lines[0])
        return lines[0]


# The module whose ``main(argv)`` each console script runs (pyproject's [project.scripts]).
ENTRY_MODULES = {"groundret": "groundret.cli", "groundviz": "groundviz.cli"}
# Commands that start engines holding process-wide state (a Ray driver) run in their own process.
OWN_PROCESS_FLAGS = ("--ray", "--ray-address")


def fresh_torch(threads: int | None) -> None:
    """Put torch's process-wide settings back to a new interpreter's: ``threads`` intra-op
    threads (what torch chose at its first import) and no deterministic-algorithms mode (a
    training run sets both for its own process). Nothing when torch was never imported."""
    torch = sys.modules.get("torch")
    if torch is not None and threads:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(False)


def run_in_process(prog: str, *args, env: dict | None = None, torch_threads: int | None = None) -> CliResult:
    """``prog ARGS`` through the console script's own function (``main`` of ``ENTRY_MODULES``), in this
    process, as a new interpreter would run it: stdout and stderr captured, ``env`` set for the
    call, ``sys.argv`` the command's, torch's threads and modes a new process's (``fresh_torch``),
    warnings shown again, and an exception the entry point lets through a traceback on stderr
    with exit status 1."""
    import contextlib
    import importlib
    import io
    import traceback
    import warnings

    main = importlib.import_module(ENTRY_MODULES[prog]).main  # the console script's function
    out, err = io.StringIO(), io.StringIO()
    saved_env = {k: os.environ.get(k) for k in (env or {})}
    cwd, argv = os.getcwd(), sys.argv
    try:
        sys.argv = [prog, *map(str, args)]  # what the console script sees (a report records its command line)
        fresh_torch(torch_threads)
        os.environ.update({k: str(v) for k, v in (env or {}).items()})
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
            warnings.simplefilter("default")
            try:
                main([str(a) for a in args])
                code = 0
            except SystemExit as exc:  # main's exit status (argparse's usage errors and --help too)
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except Exception:  # noqa: BLE001 - reported as the interpreter would, for the test to see
                traceback.print_exc()
                code = 1
    finally:
        os.chdir(cwd)
        sys.argv = argv
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return CliResult(code, out.getvalue(), err.getvalue())


def cli_command(prog: str, *args) -> list[str]:
    """argv that runs ``prog ARGS`` with this interpreter (no reliance on PATH)."""
    module = ENTRY_MODULES[prog]
    code = f"import sys; from {module} import main; sys.argv[0] = {prog!r}; main()"
    return [sys.executable, "-c", code, *map(str, args)]
