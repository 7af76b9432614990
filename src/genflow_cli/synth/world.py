"""What the training world holds: switches over the procedural minimum, one per kind of realism.

The procedural world (blobs with made-up prints on made-up floors, one Lambert light, blur and noise)
is what `World.procedural()` gives, and what the validation sets keep using, so that validation
figures stay comparable across runs. The default world adds, where each is available:
  photos    the collected photographs and material textures (synth/assets.py) as backgrounds,
            floors and object prints
  meshes    the collected household models as distractors and training targets
  lighting  photo-like light on the observed side: highlights of random roughness and metalness,
            one to three coloured lights, coloured ambient, cast shadows (the refiner's renders keep
            their plain headlight, as at test time)
  camera    the camera's vignetting, white balance, gamma and JPEG, beyond blur, noise and jitter
  clutter   tabletop clutter: many distractors close together, the camera more often behind one
  cutouts   the collected cut-out photographs of things pasted around the target and sometimes over
            it (cutouts.py): real clutter, which rendered distractors only stand in for
  grey-cad  a share of samples whose rendered model is untextured grey while the observed object
            is printed (users' CAD often has no colour)
  masked    a share of samples whose observed crop is blanked outside a mask of the target, as
            the refiner sees a masked detection at test time; a network trained with a band
            (`train refiner --mask-band`) sees the mask grown by it, so that the blank edge lies
            outside the object's outline
  mask-error  the masked samples' masks a few pixels off as a detector's are (synth/detector_masks.py;
            without it the target's exact visible mask, as ground-truth masks are)
`--without a,b` on `genflow train` turns features off, for the ablation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from ..errors import InputError

FEATURES = ("photos", "meshes", "lighting", "camera", "clutter", "cutouts", "grey-cad", "masked", "mask-error")
SHARES = ("grey-cad", "masked")  # features that are a share of the samples, not on or off
GREY_CAD_SHARE = 0.2
MASKED_SHARE = 0.5


@dataclass(frozen=True)
class World:
    photos: bool = True
    meshes: bool = True
    lighting: bool = True
    camera: bool = True
    clutter: bool = True
    cutouts: bool = True
    grey_cad: float = GREY_CAD_SHARE  # share of samples
    masked: float = MASKED_SHARE  # share of samples
    mask_error: bool = True  # the masked samples' masks detector-like, else exact
    mask_band_px: int = 0  # the masked samples' mask grown by this before the blanking (the network's own)

    @classmethod
    def procedural(cls) -> "World":
        return cls(photos=False, meshes=False, lighting=False, camera=False, clutter=False, cutouts=False, grey_cad=0.0, masked=0.0)

    def describe(self) -> str:
        """One line for a training log: the features on, and what the asset folder holds."""
        from .assets import KINDS, asset_files, asset_folder

        on = [n for n in FEATURES if getattr(self, n.replace("-", "_"))]
        if self.masked and self.mask_band_px:
            on[on.index("masked")] += f" (band {self.mask_band_px} px)"
        counts = {k: len(asset_files(k)) for k in KINDS}
        held = ", ".join(f"{n} {k}" for k, n in counts.items()) if any(counts.values()) else "nothing (`make assets` collects them)"
        return f"training world: {', '.join(on) or 'procedural'}; {asset_folder()} holds {held}"

    @classmethod
    def without(cls, names: str) -> "World":
        """The default world less the comma-separated FEATURES in `names` ("" = all on)."""
        off = [n.strip() for n in names.split(",") if n.strip()]
        unknown = [n for n in off if n not in FEATURES]
        if unknown:
            raise InputError(None, f"--without {', '.join(unknown)}: the world's features are {', '.join(FEATURES)}")
        return replace(cls(), **{n.replace("-", "_"): (0.0 if n in SHARES else False) for n in off})
