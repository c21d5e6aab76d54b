import sys

from jaxforge.deploy.cli import main

sys.exit(main())
