"""``python -m services.cli``: the ``qhil`` command, as ``python -m services.cli.app`` (the early stop first,
as there: :mod:`services.cli.early_stop`)."""
import sys

from services.cli import early_stop

early_stop.stop_quietly_until_ready(early_stop.command_of(sys.argv[1:]))

from services.cli.app import main  # noqa: E402  (after the early stop)

sys.exit(main())
