"""``python -m tca.rover.modules sim|mapper|planner ...``: run one rover module (:func:`rover.modules.entry.main`)."""

import sys

from tca.rover.modules.entry import main

sys.exit(main())
