"""The subcommands of ``splatpose``, one module each (``add_arguments`` and ``run``)."""
