import sys

from samv3d.cli import main

sys.exit(main())
