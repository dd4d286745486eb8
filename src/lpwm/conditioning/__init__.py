"""Conditioning of the world model: text encoders and inputs for training and rollouts
(paper Appendix "Context": action, language and goal-image conditioning; docs/conditioning.md).

    from lpwm.conditioning import conditioned_rollout, get_text_encoder
    roll = conditioned_rollout(model, batch, cond=2, horizon=10, instruction="push the red cube up")

Nothing heavy is imported here: `transformers` loads only when a text encoder is built.
"""
from lpwm.conditioning.helpers import (
    ConditionInputs,
    condition_inputs,
    conditioned_rollout,
    fill_text,
    fold_actions,
    fold_goal,
    text_tokens,
)
from lpwm.conditioning.text import (
    MiniLMEncoder,
    T5Encoder,
    TextEncoder,
    TextEncoderError,
    get_text_encoder,
    text_encoder_for,
)
from lpwm.nn.tokens import TextTokens

__all__ = ["ConditionInputs", "MiniLMEncoder", "T5Encoder", "TextEncoder", "TextEncoderError",
           "TextTokens", "condition_inputs", "conditioned_rollout", "fill_text", "fold_actions",
           "fold_goal", "get_text_encoder", "text_encoder_for", "text_tokens"]
