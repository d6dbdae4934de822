"""drivebet: a VQ-BeT trajectory planner for highway driving."""

from drivebet.samples import load_samples

__all__ = ["Planner", "load_samples"]


def __getattr__(name: str):
    # Planner pulls in torch; import it only when asked for.
    if name == "Planner":
        from drivebet.planner import Planner

        return Planner
    raise AttributeError(name)
