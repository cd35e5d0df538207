"""The one error type the scenarios package raises for bad input."""


class ScenarioError(Exception):
    """Bad input or an unrecoverable source fault; the message is one line naming what and where."""
