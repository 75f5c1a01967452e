"""Parameter descriptors shared by the nodes: read-only, described, with ranges when bounded."""

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor


def read_only_descriptor(description: str, low=None, high=None,
                         step=None) -> ParameterDescriptor:
    """A read-only descriptor, with an integer or floating-point range when bounded.

    Args:
        description: what the parameter means, with its unit.
        low: the smallest accepted value (an int for an integer range), or None.
        high: the largest accepted value, or None.
        step: for an integer range, the accepted step from ``low`` (default 1).
    """
    descriptor = ParameterDescriptor(description=description, read_only=True)
    if isinstance(low, int) and isinstance(high, int):
        descriptor.integer_range = [IntegerRange(from_value=low, to_value=high,
                                                 step=step or 1)]
    elif low is not None:
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(low), to_value=float(high), step=0.0)]
    return descriptor
