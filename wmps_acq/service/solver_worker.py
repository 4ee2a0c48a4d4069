"""Entry point of a solver worker process: ``python -m wmps_acq.service.solver_worker FD``.

FD is the worker's end of a socket pair inherited from the service
(`solving.ProcessSolver`); everything else arrives over it. A module of its
own, so that the classes the worker pickles are `wmps_acq.service.solving`'s,
not a ``__main__`` copy of them.

The worker ignores SIGINT and SIGTERM (a Ctrl-C or systemd's stop reaches the
whole process group; the service must publish what is solved and its offline
status first) from its first line on: set after the imports (numpy, scipy:
1-2 s), a stop in that time ended the worker with a traceback, and the
service's start with it (exit 1, where a stop gives 0).
"""

from __future__ import annotations

import signal
import sys

if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from multiprocessing.connection import Connection

    from wmps_acq.service.solving import serve

    serve(Connection(int(sys.argv[1])))
