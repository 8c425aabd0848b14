"""The masking strategies of the paper's masking ablation, as data (no torch: the CLI lists them).

A strategy says which token groups the pre-training encoder is denied and the decoder reconstructs:

- ``agents``: "complementary" (the paper's method: among the agents with a valid future, a share
  alpha = ``history_mask_ratio`` hides its history and shows its future, every other one shows its
  history and hides its future; the future is an encoder input), "random" (a share alpha of all real
  agents hides its history, MAE-style; no future is ever an input) or "none" (every history shown).
- ``future``: without the future as input ("random" / "none"), whether the hidden futures of all
  agents are reconstructed (a forecasting pretext) or not trained at all.
- ``lanes``: whether a share beta = ``lane_mask_ratio`` of the lane segments is hidden and
  reconstructed; otherwise every lane is shown and the lane term is not trained.

A loss term whose tokens the strategy never hides has weight 0 (``PretrainConfig.effective_loss_weights``).
"""

from __future__ import annotations

from dataclasses import dataclass

AGENT_MASKINGS = ("complementary", "random", "none")


@dataclass(frozen=True)
class MaskingStrategy:
    """One pre-training masking strategy: how agents are masked, and whether futures and lanes are reconstructed."""
    name: str
    agents: str  # one of AGENT_MASKINGS
    future: bool  # the (hidden) futures are reconstructed
    lanes: bool  # lanes are masked and reconstructed
    description: str

    @property
    def future_as_input(self) -> bool:
        """Whether the encoder sees futures ("complementary" agent masking)."""
        return self.agents == "complementary"

    def targets(self) -> tuple[bool, bool, bool]:
        """Which of the (future, history, lane) losses train, in ``PretrainConfig.loss_weights`` order."""
        return (self.future, self.agents != "none", self.lanes)


def _strategy(name: str, agents: str, future: bool, lanes: bool, description: str) -> MaskingStrategy:
    return MaskingStrategy(name, agents, future, lanes, description)


MASKING_STRATEGIES: dict[str, MaskingStrategy] = {
    s.name: s
    for s in (
        _strategy("complementary", "complementary", True, True,
                  "the paper's: complementary history/future masking of the agents (future as input) + lane masking"),
        _strategy("complementary-agents", "complementary", True, False,
                  "complementary history/future masking of the agents (future as input); lanes all shown"),
        _strategy("history+future+lane", "random", True, True,
                  "random history masking + every future reconstructed (future not an input) + lane masking"),
        _strategy("history+future", "random", True, False,
                  "random history masking + every future reconstructed (future not an input); lanes all shown"),
        _strategy("history+lane", "random", False, True,
                  "random history masking + lane masking; futures neither input nor reconstructed"),
        _strategy("history", "random", False, False,
                  "random history masking only; futures neither input nor reconstructed, lanes all shown"),
        _strategy("future+lane", "none", True, True,
                  "every future reconstructed from the full histories + lane masking"),
        _strategy("future", "none", True, False,
                  "every future reconstructed from the full histories and lanes (forecasting as the pretext)"),
        _strategy("lane", "none", False, True,
                  "lane masking only; histories all shown, futures neither input nor reconstructed"),
    )
}
DEFAULT_MASKING = "complementary"
