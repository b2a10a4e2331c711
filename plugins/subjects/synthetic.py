"""Subject source ``synthetic``: the procedural adolescent torso of :mod:`exutorso.geometry.anatomy`.

Options (case file ``[subject.options]``): ``preset`` ('scoliosis': Lenke 1 type, 'lenke5': Lenke 5 type, or 'healthy') and every
generator parameter of :data:`exutorso.geometry.anatomy.DEFAULTS`; ``None`` (the default) keeps the
preset's value. Values are checked here, with the option name in the message.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from exutorso.geometry import anatomy
from exutorso.geometry.subject import Subject


class SyntheticSubject:
    name: ClassVar[str] = "synthetic"
    version: ClassVar[str] = "0.1.0"
    options: ClassVar[dict[str, Any]] = {"preset": "scoliosis"} | {k: None for k in anatomy.DEFAULTS["scoliosis"]}

    def __init__(self, **options: Any) -> None:
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            raise ValueError(f"synthetic subject: unknown option(s) {unknown}; valid: {sorted(self.options)}")
        opts = dict(self.options) | options
        preset = opts.pop("preset")
        if preset not in anatomy.DEFAULTS:
            raise ValueError(f"synthetic subject: option 'preset' = {preset!r}; valid: {sorted(anatomy.DEFAULTS)}")
        self.preset = preset
        self.overrides = {k: v for k, v in opts.items() if v is not None}
        # validate values now (clear message naming the option) without building meshes
        try:
            anatomy._params(preset, self.overrides)
        except ValueError as e:
            raise ValueError(f"synthetic subject option: {e}") from None

    def build(self, base_dir: Path | None = None) -> Subject:
        return anatomy.generate(self.preset, **self.overrides)
