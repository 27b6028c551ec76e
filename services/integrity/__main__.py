import sys

from services.integrity.service import IntegrityService

sys.exit(IntegrityService.main())
