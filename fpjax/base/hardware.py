"""Published peak rates of the deployment computer, for roofline estimates (no JAX, no torch).

Jetson Orin NX 16 GB in the "Super" power mode: an Ampere GPU with 32 tensor cores at 1.173 GHz,
256 dense FP16 FLOPs per tensor core per clock (9.6 TFLOP/s), and 102.4 GB/s of LPDDR5.
"""

ORIN_NX_FP16_FLOPS = 32 * 1.173e9 * 256  # 9.6e12
ORIN_NX_BYTES_PER_S = 102.4e9
