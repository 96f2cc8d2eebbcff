"""The file an identification writes (model.json) and the analysis service's `analysis/load`
reads: its schema, apart from the service so that offline tools need no Zenoh to write it."""

from __future__ import annotations

import msgspec

from protocol.messages import FixationModel


class IdentifiedModel(msgspec.Struct, frozen=True, kw_only=True):
    """The file an identification writes (model.json) and `analysis/load` reads."""

    model: FixationModel
