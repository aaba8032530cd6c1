"""How a job on the cluster ends when it does not end with an answer."""


class JobTimeout(RuntimeError):
    """No progress for longer than the timeout: no worker of a needed role, or none answering."""


class JobRefused(RuntimeError):
    """Every worker of a needed role refused the job (e.g. its simulator is not allowed).

    ``job_fault``: some refusal blames the job's own simulator, policy or data, which
    would fail alike anywhere, so a command exits 2 for it as ``solve`` does.
    """

    def __init__(self, message: str, *, job_fault: bool = False) -> None:
        super().__init__(message)
        self.job_fault = job_fault


class JobUnsendable(ValueError):
    """The job does not fit the messages workers accept (a simulator name past 128
    characters, say): refused before any work, a usage error."""


class JobCancelled(RuntimeError):
    """:meth:`ClusterJob.cancel` was called while the job ran."""
