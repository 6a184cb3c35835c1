"""The ``cider`` command's entry point: the signals are set before anything is imported.

An interrupt (Ctrl-C, SIGINT or SIGTERM) at any moment, while Python imports torch and
pycolmap, while click parses the flags, inside a stage or while the process exits, ends the
run the same way: one line, exit code 130, the lock released and no temporary file left (the
stages' ``finally`` blocks and atomic writes see to those).  So this module imports only the
standard library before it sets the handlers.
"""
import signal
import sys

INTERRUPTED = "error: interrupted; finished work is kept: rerun the same command to resume"


def _on_sigterm(signum, frame):
    raise KeyboardInterrupt


def install_sigterm_handler() -> None:
    """Make SIGTERM (``kill PID``, a job scheduler's stop) end a run like Ctrl-C does.

    It raises KeyboardInterrupt in the main thread, so the atomic writes delete their temporary
    files, the workspace lock is released and the exit is 130 with the resume hint.  SIGINT
    gets Python's own handler back too: a shell starts background jobs (``cider ... &``) with
    SIGINT ignored, and Python keeps an inherited "ignore", so ``kill -INT`` would do nothing.
    """
    signal.signal(signal.SIGTERM, _on_sigterm)
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _exit(code: int, message: str | None = None) -> None:
    """Exit with ``code``; signals arriving from here on are ignored (the run is over)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if message:
        print(message, file=sys.stderr, flush=True)
    sys.exit(code)


def main(args=None) -> None:
    install_sigterm_handler()
    # Held back while the libraries load: the threads they start (OpenBLAS's, for one) inherit
    # the blocked signals, so an interrupt always reaches the main thread, never a library thread
    # (where, during pycolmap's import, glog's handler would kill the process).
    blocked = hasattr(signal, "pthread_sigmask")
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, (signal.SIGINT, signal.SIGTERM)) if blocked else None
    try:
        try:
            import click

            from cli.main import cli
        finally:
            if blocked:
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # an interrupt held back arrives now

        try:
            code = cli.main(args=args, prog_name="cider", obj={}, standalone_mode=False)
        except click.exceptions.Abort:  # click's form of an interrupt while it parses
            raise KeyboardInterrupt from None
        except click.ClickException as e:  # a usage error: click's own message and code
            e.show()
            code = e.exit_code
    except KeyboardInterrupt:
        _exit(130, INTERRUPTED)
    except SystemExit as e:  # a command's own exit (an error already reported)
        _exit(e.code if isinstance(e.code, int) else 1)
    _exit(code if isinstance(code, int) else 0)
