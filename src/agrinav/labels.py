"""The label encoding that every part of AgriNav shares (the spec's): 1 = rice, the protected crop;
2 = weed. Detectors, datasets, evaluation, the ``/weeddet/detections`` class ids and the spray boom's
rice veto all read it from here. Imports nothing."""

RICE: int = 1  # the protected crop class (CWFID's crop maps to it too)
WEED: int = 2
CLASS_NAMES: dict[int, str] = {RICE: "rice", WEED: "weed"}
