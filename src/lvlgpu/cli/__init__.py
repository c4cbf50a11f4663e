"""The command line: one thin module per command over the library.

Each command module defines ``add_arguments(parser)`` and ``run(args) -> int`` and imports the
library (and any heavy backend) inside ``run`` only, so ``lvlgpu --help`` stays fast.
"""
