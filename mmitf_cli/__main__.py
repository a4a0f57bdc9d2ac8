"""``python -m mmitf_cli``: the ``mmitf`` command."""

from mmitf_cli.main import main

raise SystemExit(main())
