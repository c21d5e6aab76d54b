import sys

from jaxforge.evaluate.cli import main

sys.exit(main())
