"""The ``sim`` source: the simulated controller, with ground truth (see ``README.md``)."""
