import sys

from services.cpf.service import CpfService

sys.exit(CpfService.main())
