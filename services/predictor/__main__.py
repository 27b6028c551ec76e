import sys

from services.predictor.service import PredictorService

sys.exit(PredictorService.main())
