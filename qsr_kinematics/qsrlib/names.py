"""The QSRlib calculus names, in a module with no imports: `qsrk --help` lists them without loading numpy."""

CALCULI = ("rcc2", "rcc4", "rcc5", "rcc8", "qtcbs", "qtccs", "argd")
