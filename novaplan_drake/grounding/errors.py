"""The grounding stage's error type.

Bad input to a grounding function (empty arrays, NaN-only depth, shapes that
do not match) raises `GroundingError` with the offending field named, so that
a caller can tell a malformed request from a video that simply could not be
grounded (the latter is a result with a reason, never an exception).
"""


class GroundingError(ValueError):
    """Input that the grounding geometry cannot work with.

    It subclasses ValueError so that callers which already catch bad values
    (as the data contracts in novaplan_drake.types raise them) keep working.
    """
