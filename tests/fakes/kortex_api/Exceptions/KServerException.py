from .KException import KException


class KServerException(KException):
    """An error the arm answered with (bad parameter, wrong servoing mode, in fault...)."""
