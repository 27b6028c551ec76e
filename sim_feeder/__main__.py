import sys

from sim_feeder.feeder import SimFeeder

sys.exit(SimFeeder.main())
