import sys

from services.sivia_worker.service import SiviaWorker

sys.exit(SiviaWorker.main())
