class SimloopError(Exception):
    """Bad input to simloop; the message is one line naming what and where."""
