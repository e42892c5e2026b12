"""User-facing errors: each names the file, key, joint or stage and the valid range."""


class SwishbenchError(Exception):
    """An error caused by bad input or configuration; the CLI prints it without a traceback."""

    exit_code = 2  # the CLI's exit status for it: bad input


class CannotJudgeError(SwishbenchError):
    """A comparison or gate could not reach a verdict (a worker failed, the base is out of
    reach, threads cannot be pinned): not a pass, and not bad input."""

    exit_code = 3


class ConfigError(SwishbenchError):
    """A configuration file failed validation."""


class PoseError(SwishbenchError):
    """A pose is invalid (outside the joint limits, non-finite, wrong shape)."""


class BakeFileError(SwishbenchError):
    """A bake file is missing, truncated, or of another format version."""


class ExecutorError(SwishbenchError):
    """The bake's executor can't run: Dask missing, a scheduler that does not answer, a lost cluster."""


class NumericRangeError(SwishbenchError):
    """A model's values can leave the range of the precision a runtime stores them in."""
