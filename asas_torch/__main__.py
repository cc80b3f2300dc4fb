import sys

from asas_torch.cli import main

sys.exit(main())
