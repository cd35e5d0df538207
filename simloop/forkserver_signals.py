"""Imported first by the job workers' forkserver, so that every worker it forks ignores the
stop signals from its first instruction (``simloop.interrupts.ignore_stop_signals``): a
Ctrl-C, SIGTERM or SIGHUP sent to the process group while a worker starts would otherwise
raise in its start-up, before the worker's own code could ignore it, and print a traceback.
The driver answers the signal by cancelling its jobs."""

from simloop.interrupts import ignore_stop_signals

ignore_stop_signals()
