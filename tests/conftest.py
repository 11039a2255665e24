"""Suite-wide set-up."""

import signal


def pytest_configure(config):
    # A suite started in the background by a non-interactive shell (`cmd &` in a script, as some
    # CI runners and nohup do) inherits SIGINT ignored, and Python then installs no Ctrl-C
    # handler: the tests that press Ctrl-C (in this process, or in a `pourfeel collect` they
    # start, which inherits the disposition) would see nothing happen. Restore Python's own
    # handler; child processes then start with the default disposition again.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
