class KException(Exception):
    """Base of the Kortex exceptions, built from a description as the wheel's is."""

    def __init__(self, description: str) -> None:
        self.description = description
        super().__init__(self.description)

    def __str__(self) -> str:
        return f"Error encountered description: {self.description}"
