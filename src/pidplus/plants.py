"""``pidplus.plants``: the public name of :mod:`pidplus.sim.plants`, importable as a module path.

``from pidplus.plants import reeling_machine`` works as ``pidplus.plants.reeling_machine`` does:
this module replaces itself in :data:`sys.modules` by :mod:`pidplus.sim.plants`, so both spellings
give the same module object (one implementation, no copies of its names). Like the package root, it
belongs to the top layer (docs/architecture.md).
"""

import sys

from pidplus.sim import plants as _plants

sys.modules[__name__] = _plants
