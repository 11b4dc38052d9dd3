# VGGT-1B, the released facebook/VGGT-1B architecture (equal to shared/reference/vggt-1b-config.json).
img_size: 518
patch_size: 14
embed_dim: 1024
depth: 24
num_heads: 16
mlp_ratio: 4.0
num_register_tokens: 4
qk_norm: true
rope_freq: 100
init_values: 0.01
aa_order: [frame, global]
aa_block_size: 1
patch_embed: {kind: dinov2, embed_dim: 1024, depth: 24, num_heads: 16, mlp_ratio: 4.0,
  num_register_tokens: 4, init_values: 1.0, interpolate_antialias: true, interpolate_offset: 0.0}
camera_head: {trunk_depth: 4, num_heads: 16, mlp_ratio: 4, init_values: 0.01}
dense_head:
  features: 256
  out_channels: [256, 512, 1024, 1024]
  intermediate_layer_idx: [4, 11, 17, 23]
track_head: {features: 128, iters: 4, stride: 2, corr_levels: 7, corr_radius: 4, hidden_size: 384}
