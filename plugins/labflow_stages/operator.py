"""The `operator-slides` device: a person exchanges slides when the terminal asks.

A ``SlideHandler`` for benches without a slide robot. The run waits at each prompt; the
simulated clock does not advance while it waits for the person.
"""

from __future__ import annotations

import asyncio
import sys
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class OperatorParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    camera_prompt: str = Field("Place slide {batch} under the camera, then press Enter")
    bed_prompt: str = Field("Move slide {batch} onto the probe bed, then press Enter")


class OperatorSlides:
    Params = OperatorParams

    def __init__(self, camera_prompt: str = OperatorParams.model_fields["camera_prompt"].default,
                 bed_prompt: str = OperatorParams.model_fields["bed_prompt"].default) -> None:
        self.camera_prompt, self.bed_prompt = camera_prompt, bed_prompt

    async def open(self) -> None:
        if not sys.stdin.isatty():
            raise RuntimeError("operator-slides asks a person at the terminal, and there is none")

    async def close(self) -> None:
        pass

    async def present(self, batch: str) -> dict[str, Any]:
        await self._ask(self.camera_prompt.format(batch=batch))
        return {}

    async def load(self, batch: str) -> None:
        await self._ask(self.bed_prompt.format(batch=batch))

    async def _ask(self, prompt: str) -> None:
        try:
            await asyncio.to_thread(input, f"\n{prompt} ")
        except EOFError:
            raise RuntimeError("the terminal closed while waiting for the operator") from None
