"""User-facing errors: each names the file, key, joint or stage and the valid range."""


class SwishbenchError(Exception):
    """An error caused by bad input or configuration; the CLI prints it without a traceback."""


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
