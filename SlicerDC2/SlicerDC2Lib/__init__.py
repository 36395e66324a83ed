"""Everything SlicerDC2's logic does that is not a Slicer GUI call.

- :mod:`.runner`: build the ``dc2`` command line, run it as a child process,
  parse its JSON-lines progress, cancel it (pure Python).
- :mod:`.results`: read ``report.json``, image geometry and ``trajectory.csv``;
  LPS -> RAS placement (numpy; SimpleITK for headers).
- :mod:`.live`: the Live mode: ``dc2 live``'s command line from an OpenIGTLinkIF
  connector's settings, the child process and its stop (SIGINT) (pure Python).
- :mod:`.export`: frames from Slicer arrays -> a temporary ``.igs.mha`` for dc2;
  the frames' pixel scale and poses from their whole transform to world.
- :mod:`.nodes`: MRML helpers (sequence -> frames, the transforms above an image
  per frame, trajectory -> transform sequence, prostate terminology, the live
  poses' parent transform); need ``slicer`` MRML but no Qt.

Plain modules, importable without Slicer, so they are tested outside it
(``tests/slicer/``).
"""

import importlib.util as _util
import sys as _sys
from pathlib import Path as _Path

# runner and live use two pure-Python modules of dc2core (options, errors). Before dc2core is
# installed into Slicer's Python (the module's first use asks to), they come from the checkout the
# module sits in, so that the module loads at all; the install then replaces them.
_CHECKOUT = _Path(__file__).resolve().parents[2]
if _util.find_spec("dc2core") is None and (_CHECKOUT / "dc2core" / "options.py").is_file():
    _sys.path.append(str(_CHECKOUT))

