import sys

from lcd_jax.cli import main

sys.exit(main())
