"""The ``hierloc`` command line: its verbs and the one runner every program's main shares."""
