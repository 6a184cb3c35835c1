"""The inference engine of the CIDER network: how a forward without gradients runs on the CPU.

The network (:mod:`..network`) defines the layers and the plain forward that training and
autograd use.  Without gradients its forward hands over to this engine (:func:`logits`), which
computes the same values (to float rounding) in a fraction of the memory and time, chosen by
the :class:`InferenceOptions` stored on the network:

* :mod:`.options`: :class:`InferenceOptions`, the engine's switches;
* :mod:`.optimize`: :func:`for_inference` (BatchNorm folded, channels-last weights, the options);
* :mod:`.inference`: the forward's cost volume and regularisation as inference runs them;
* :mod:`.volume`: the cost volume in depth chunks, in place;
* :mod:`.streamed`: the regularisation in depth slabs (:mod:`.slabs`), layer by layer on
  oneDNN's fused operators or the compiled kernels (:mod:`.ops`, :mod:`.agckernel`);
* :mod:`.tiling`: the forward in overlapping spatial tiles under a memory budget.
"""
from .inference import logits
from .optimize import channels_last, fold_batchnorm, for_inference
from .options import InferenceOptions
from .tiling import estimate_bytes, plan_tile, tiled_forward

__all__ = ["InferenceOptions", "logits", "for_inference", "fold_batchnorm", "channels_last", "tiled_forward",
           "plan_tile", "estimate_bytes"]
