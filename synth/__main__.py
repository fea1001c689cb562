"""``python -m synth ...`` is ``nerflab synth ...``."""

import sys

from pipeline.commands.main import main

sys.exit(main(["synth", *sys.argv[1:]]))
