"""Imported by the forkserver before it forks SUMO workers: each starts with libsumo loaded."""

from scenarios.sumo.worker import import_libsumo

libsumo = import_libsumo()
