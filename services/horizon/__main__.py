import sys

from services.horizon.service import HorizonService

sys.exit(HorizonService.main())
