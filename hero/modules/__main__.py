"""``python -m tca.hero.modules NAME... [--scenario S --seed N]``: host those Hero modules in this process."""
from __future__ import annotations

from .host import main

raise SystemExit(main())
