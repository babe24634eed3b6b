"""The one exception the CLI turns into a one-line message and exit code 1."""


class BadInput(Exception):
    """Input that cannot be processed (missing file, wrong stage, empty mask, ...).

    The message names the file and the problem; the CLI prints it without a traceback.
    """


class EmptyFrame(BadInput):
    """A frame of a sequence with no voxel inside the mask (a segmentation that failed there):
    tracking leaves it out; a stage that needs that frame stops."""


class RunFailed(Exception):
    """A run that started but could not finish (diverging optimisation, ...)."""
