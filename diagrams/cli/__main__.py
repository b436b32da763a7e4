"""``python -m pss_drake.diagrams.cli``: the ``pss-drake`` command."""

from pss_drake.diagrams.cli import main

raise SystemExit(main())
