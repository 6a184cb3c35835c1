"""The switches of the inference engine, in one frozen object passed down the inference path.

Every switch keeps the network's values (to float rounding); each trades speed or memory.  The
defaults are what ``cider depth`` runs; ``benchmarks/speed.py inference`` turns them off one by
one (its ``--no-...`` flags) to measure what each gives (docs/BENCHMARKS.md).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass(frozen=True)
class InferenceOptions:
    """How a CIDER forward without gradients runs (:func:`~.inference.logits`)."""

    #: depth planes per slab of the streamed regularisation (None: :func:`~.slabs.default_depth_slab`
    #: of the volume; 0: not streamed, the whole volume layer by layer as in training)
    depth_slab: Optional[int] = None
    #: warp each cost-volume chunk's planes in blocks, warped as a batch, one block per thread
    #: (:func:`~.volume.plane_blocks`); False: one batch element per view
    plane_blocks: bool = True
    #: sample the source features on the CPU in channels-last layout (the same values)
    channels_last_sampling: bool = True
    #: the 1-channel output heads as plane-wise 2D convolutions (:func:`~.ops.head_by_planes`);
    #: False: as the 3D convolutions they are
    plane_heads: bool = True
    #: the streamed path's convolutions on the CPU as oneDNN's fused operators (:func:`~.ops.conv`,
    #: :func:`~.ops.deconv`), its skip sums and heads in the compiled kernel where built; False:
    #: the modules, with the ReLUs and sums as passes of their own
    fused_ops: bool = True
    #: the residual block's convolutions and the U-Nets' transposed ones (with their skip sums) on
    #: the compiled kernel, where it has its fast version for the CPU (AVX-512:
    #: ``agckernel.conv_planes``, ``agckernel.deconv_planes``); False: as :attr:`fused_ops` says
    plane_convs: bool = True
    #: CPU slabs enlarged to the size at which ATen runs a convolution in oneDNN
    #: (:func:`~.slabs.planes_for_fast_conv`); False: slabs of the planes asked for (small volumes
    #: in tests)
    onednn_slabs: bool = True
