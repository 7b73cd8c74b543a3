from .KException import KException


class KClientException(KException):
    """An error raised on the client side before anything reached the arm."""
