"""The learner's one exception type; the ``simloop`` command maps it to exit status 2."""


class DgsmError(ValueError):
    """Bad input to the learner; the message is one line naming the parameter and the problem."""
