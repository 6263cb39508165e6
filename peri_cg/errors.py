"""The exceptions peri_cg raises: one hierarchy, so an application catches `PeriCGError` once.

    PeriCGError
    ├── InputError (also a ValueError)   bad input: the message names the field and a fix
    │   ├── SingularSystem               a level's constrained problem is singular (a mechanism,
    │   │                                a piece held by no displacement condition)
    │   └── (app.scene.SceneError, solvers.stability.StabilityError)
    └── NumericalError (also a RuntimeError)
        ├── SingularBlock                K_ff of a coarsening step is singular
        └── SolverError                  PETSc/MUMPS failed or diverged: reason, prefix, iterations
"""


class PeriCGError(Exception):
    """Base of every error peri_cg raises on purpose. It pickles with its attributes (`field`,
    ...), whatever its subclass's constructor, so that it can travel between MPI ranks."""

    def __reduce__(self):
        return _rebuild, (type(self), self.args, self.__dict__)


def _rebuild(cls, args, state):
    error = Exception.__new__(cls)
    error.args = args
    error.__dict__.update(state)
    return error


class InputError(PeriCGError, ValueError):
    """Bad input: the message names the field and says how to fix it.

    `field`, when given, is the scene key the error is about (e.g. "coarsening.levels"), so that a
    scene run can report it without parsing the message.
    """

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


class NumericalError(PeriCGError, RuntimeError):
    """A computation failed although its input was accepted."""


class SingularBlock(NumericalError):
    """K_ff is singular: some excluded DOFs are not held by any retained DOF."""


class SolverError(NumericalError):
    """A PETSc/MUMPS factorization or solve failed: the message gives the reason, the options prefix
    and the iteration count."""


class SingularSystem(InputError):
    """The constrained problem of a level is singular: the solve is refused."""
