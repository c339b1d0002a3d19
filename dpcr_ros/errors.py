"""Exception types of dpcr_ros: every bad input raises one of these with a clear message."""


class DpcrError(ValueError):
    """Base class of every error dpcr_ros raises on bad input."""


class InvalidCloudError(DpcrError):
    """A point cloud is empty, has the wrong shape, or holds only non-finite points."""


class InvalidTransformError(DpcrError):
    """A rigid transform or quaternion is malformed (NaN, zero norm, not a rotation)."""


class DegenerateCorrespondencesError(DpcrError):
    """Too few correspondences, or correspondences that do not fix a rigid transform (collinear)."""


class NoHypothesesError(DpcrError):
    """A hypothesis list is empty where at least one hypothesis is needed."""


class CheckpointError(DpcrError):
    """A model checkpoint is missing, truncated, corrupt or does not match the model."""


class DatasetError(DpcrError):
    """A benchmark or Decision PCR dataset on disk is malformed."""


class VerificationCancelled(Exception):
    """A verification was cancelled by its caller (``cancel.is_set()``, e.g. a node shutting down). Not a DpcrError:
    nothing was wrong with the input."""
