"""Exit codes and the user-error type shared by the ``hdrcap`` commands."""

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_CAMERA = 3
EXIT_OPENCL = 4


class UserError(Exception):
    """An error in what the user asked for; printed as one line, exit code 2."""
