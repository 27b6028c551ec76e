import sys

from services.positioner.service import PositionerService

sys.exit(PositionerService.main())
