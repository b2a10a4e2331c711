"""The error of a bad input (a case, a study, a design table): a ``ValueError`` that names
the file, the key and what would be valid. The command line turns it into exit code 2."""


class CaseError(ValueError):
    """A case file or an override is invalid."""
