import sys

from ftdo_jax.cli import main

sys.exit(main())
