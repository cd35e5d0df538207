"""Imported first by the job workers' forkserver, so that every process it forks starts with
Ctrl-C and SIGHUP ignored: sent to the process group while a worker starts, they would
otherwise raise in its start-up, before the worker's own code could ignore them, and print a
traceback. The driver answers them by cancelling its jobs. SIGTERM keeps its default here: the
forkserver is shared by every forkserver process of the driver (a ``multiprocessing.Pool``, the
SUMO workers), and those are stopped with SIGTERM; a job worker ignores it once it runs."""

import signal

from simloop.interrupts import ignore_stop_signals

ignore_stop_signals((signal.SIGINT, signal.SIGHUP))
