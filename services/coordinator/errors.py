"""How a job on the cluster ends when it does not end with an answer."""


class JobTimeout(RuntimeError):
    """No progress for longer than the timeout: no worker of a needed role, or none answering."""


class JobRefused(RuntimeError):
    """Every worker of a needed role refused the job (e.g. its simulator is not allowed)."""


class JobCancelled(RuntimeError):
    """:meth:`ClusterJob.cancel` was called while the job ran."""
