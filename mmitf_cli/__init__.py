"""The ``mmitf`` command line (:mod:`mmitf_cli.main`)."""
