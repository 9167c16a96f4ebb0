import sys

from sb3_mattar.benchmark.cli import main

sys.exit(main())
