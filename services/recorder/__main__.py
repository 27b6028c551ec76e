import sys

from services.recorder.service import RecorderService

sys.exit(RecorderService.main())
