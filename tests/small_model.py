"""The smallest USS config the export tests train and run in a few seconds: the tiny config's layout with every
width, depth and head count cut down (a ViT image encoder at 64 px, so nothing is loaded from a checkpoint)."""

from uss_serve import model_config as mc

SMALL_CONFIG = mc.get_config("tiny").replace(
    vision=mc.VisionConfig(image_size=64, patch_size=16, width=64, layers=2, heads=2),
    text=mc.TextConfig(width=32, layers=1, heads=2, output_dim=32),
    dim=64,
    prompt_dim=64,
    num_queries=4,
    memory_length=2,
    memory_heads=2,
    fusion_heads=2,
    decoder_heads=2,
    wm_heads=2,
    wm_ffn=128,
    depth_bins=8,
    mask_channels=4,
    point_box_px=20.0,
)
