class KException(Exception):
    """Base of the Kortex exceptions."""

    def __init__(self, error_code: int, error_sub_code: int, description: str = "") -> None:
        super().__init__(description)
        self._error_code = error_code
        self._error_sub_code = error_sub_code
        self._description = description

    def get_error_code(self) -> int:
        return self._error_code

    def get_error_sub_code(self) -> int:
        return self._error_sub_code

    def __str__(self) -> str:
        return f"Server error name={self._error_code}, sub name={self._error_sub_code} => {self._description}"
