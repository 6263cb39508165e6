"""The command-line options of the scripts that run the seed's composite bar (composite_bar_crack.py,
verify_invariance.py): spacing, levels, stiffness contrast and the exact method's schur_from."""

# coarsening.exact.SCHUR_FROM, written here so that the options parse before petsc4py is initialized
SCHUR_FROM = ("level_0", "previous_level")


def add_bar_options(parser) -> None:
    parser.add_argument("--spacing", type=float, default=0.025)
    parser.add_argument("--levels", type=int, default=3)
    parser.add_argument("--contrast", type=float, default=10.0)
    parser.add_argument("--schur-from", default=SCHUR_FROM[0], choices=SCHUR_FROM,
                        help="the exact method's schur_from: every level condensed from level 0 or from the "
                             "previous level")
