import sys

from services.recorder.service import Recorder

sys.exit(Recorder.main())
