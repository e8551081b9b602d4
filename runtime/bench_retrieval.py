"""Placeholder: filled by its issue."""


def add_parsers(verbs) -> None:
    pass
