"""The DDIM scheduler the specialist samples with: diffusers' `DDIMScheduler`, stepping to the
next listed timestep.

diffusers' `DDIMScheduler.step` always steps from t to ``t - num_train_timesteps //
num_inference_steps``, whatever `timestep_spacing` listed (diffusers issue #11347, open). With
the "linspace" spacing the 5 steps of 100 are [99, 74, 50, 25, 0], so each update lands at the
noise level of 79 / 54 / 30 / 5 while the next call labels its input 74 / 50 / 25 / 0, and the
last call is told t = 0 (noise std 0.025) for an input of std 0.105. "trailing" ([99, 79, ...,
19]) and "leading" ([80, ..., 0]) list steps T // steps apart, where the two agree.

`DDIMScheduler` here steps to the next entry of `timesteps` (the clean sample, `final_alpha_cumprod`,
after the last), on every path: the eager loop calls its `step`, and the fast path and the ONNX
graph (`inference.DDIMSteps`) take their coefficients from `previous_timestep`.
"""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler as _DiffusersDDIM
from diffusers.schedulers.scheduling_ddim import DDIMSchedulerOutput
from diffusers.utils.torch_utils import randn_tensor


class DDIMScheduler(_DiffusersDDIM):
    """`diffusers.DDIMScheduler` whose `step` goes from `timesteps[i]` to `timesteps[i + 1]`."""

    def previous_timestep(self, timestep) -> int:
        """The listed timestep after `timestep` (-1 after the last: the clean sample)."""
        if self.num_inference_steps is None:
            raise ValueError("call set_timesteps before stepping the scheduler")
        ts = self.timesteps.tolist()
        t = int(timestep)
        if t not in ts:
            raise ValueError(f"timestep {t} is not one of the scheduler's timesteps {ts}")
        i = ts.index(t)
        return ts[i + 1] if i + 1 < len(ts) else -1

    def step(self, model_output: torch.Tensor, timestep, sample: torch.Tensor, eta: float = 0.0,
             use_clipped_model_output: bool = False, generator: torch.Generator | None = None,
             variance_noise: torch.Tensor | None = None, return_dict: bool = True):
        """diffusers' DDIM update (formula 12 of the DDIM paper) from `timestep` to
        `previous_timestep(timestep)`; arguments and outputs as `diffusers.DDIMScheduler.step`."""
        t = int(timestep)
        prev = self.previous_timestep(t)
        a_t = self.alphas_cumprod[t]
        a_prev = self.alphas_cumprod[prev] if prev >= 0 else self.final_alpha_cumprod
        b_t = 1 - a_t
        kind = self.config.prediction_type
        if kind == "epsilon":
            x0, eps = (sample - b_t ** 0.5 * model_output) / a_t ** 0.5, model_output
        elif kind == "sample":
            x0 = model_output
            eps = (sample - a_t ** 0.5 * x0) / b_t ** 0.5
        elif kind == "v_prediction":
            x0 = a_t ** 0.5 * sample - b_t ** 0.5 * model_output
            eps = a_t ** 0.5 * model_output + b_t ** 0.5 * sample
        else:
            raise ValueError(f"prediction_type must be epsilon, sample or v_prediction, got {kind!r}")
        if self.config.thresholding:
            x0 = self._threshold_sample(x0)
        elif self.config.clip_sample:
            x0 = x0.clamp(-self.config.clip_sample_range, self.config.clip_sample_range)
        std = eta * ((1 - a_prev) / b_t * (1 - a_t / a_prev)) ** 0.5
        if use_clipped_model_output:
            eps = (sample - a_t ** 0.5 * x0) / b_t ** 0.5
        prev_sample = a_prev ** 0.5 * x0 + (1 - a_prev - std ** 2) ** 0.5 * eps
        if eta > 0:
            if variance_noise is not None and generator is not None:
                raise ValueError("pass either generator or variance_noise, not both")
            if variance_noise is None:
                variance_noise = randn_tensor(model_output.shape, generator=generator, device=model_output.device,
                                              dtype=model_output.dtype)
            prev_sample = prev_sample + std * variance_noise
        if not return_dict:
            return prev_sample, x0
        return DDIMSchedulerOutput(prev_sample=prev_sample, pred_original_sample=x0)
