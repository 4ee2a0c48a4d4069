"""Entry point of a solver worker process: ``python -m wmps_acq.service.solver_worker FD``.

FD is the worker's end of a socket pair inherited from the service
(`solving.ProcessSolver`); everything else arrives over it. A module of its
own, so that the classes the worker pickles are `wmps_acq.service.solving`'s,
not a ``__main__`` copy of them.
"""

from __future__ import annotations

import sys
from multiprocessing.connection import Connection

from wmps_acq.service.solving import serve

if __name__ == "__main__":
    serve(Connection(int(sys.argv[1])))
