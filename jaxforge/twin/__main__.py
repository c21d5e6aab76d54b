import sys

from jaxforge.twin.cli import main

sys.exit(main())
