"""The one exception type users see for bad input."""


class InputError(ValueError):
    """Bad input: the message names the field and says how to fix it.

    `field`, when given, is the scene key the error is about (e.g. "coarsening.levels"), so that a
    scene run can report it without parsing the message.
    """

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field
