"""The detector weights shipped in the package (``bundled.pt``, ``bundled_accurate.pt``; docs/MODEL_CARD.md).

Names only, without torch, so that configuration can check a ``detection.model`` value before anything
loads; :mod:`agrinav.perception.models` loads them.
"""

# the weights shipped in the package, by the name a model argument takes (docs/MODEL_CARD.md):
# "bundled", the default: the fast one; "bundled-accurate": 1.2 points more AP50 at 0.55-0.95x its speed
BUNDLED_MODELS = {"bundled": "bundled.pt", "bundled-accurate": "bundled_accurate.pt"}
