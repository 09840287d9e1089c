import sys

from gtkit.cli import main

sys.exit(main())
