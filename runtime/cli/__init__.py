"""The ``hierloc`` command line: its verbs (:mod:`hierloc.cli.main`) and the one runner every
program's main shares (:mod:`hierloc.cli.run`)."""


def console_main() -> None:
    # Imported here, not above: ``hierloc.cli.run`` (the runner the bench and export share) must not
    # pull in every verb's module.
    from .main import console_main as main

    main()
