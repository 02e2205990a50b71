"""matplotlib without a display, for the PNG reports of the steps and of `rdc eval`."""


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
