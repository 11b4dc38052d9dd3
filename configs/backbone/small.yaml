# A mid-size VGGT (about 1/40 of VGGT-1B) for CPU benchmarks and quick experiments: 256-d tokens,
# 8 alternating blocks, the DPT heads reading 4 of the 8 layers as VGGT-1B reads 4 of 24.
img_size: 518
patch_size: 14
embed_dim: 256
depth: 8
num_heads: 4
mlp_ratio: 4.0
num_register_tokens: 4
qk_norm: true
rope_freq: 100
init_values: 0.01
aa_order: [frame, global]
aa_block_size: 1
patch_embed: {kind: dinov2, embed_dim: 256, depth: 4, num_heads: 4, mlp_ratio: 4.0, num_register_tokens: 4,
              init_values: 1.0, interpolate_antialias: true, interpolate_offset: 0.0}
camera_head: {trunk_depth: 2, num_heads: 4, mlp_ratio: 4, init_values: 0.01}
dense_head: {features: 64, out_channels: [64, 128, 256, 256], intermediate_layer_idx: [1, 3, 5, 7]}
track_head: {features: 64, iters: 4, stride: 2, corr_levels: 4, corr_radius: 3, hidden_size: 128}
