# A tiny VGGT for CPU tests and demos: same architecture as VGGT-1B, 64-d tokens, 4 alternating blocks.
img_size: 518
patch_size: 14
embed_dim: 64
depth: 4
num_heads: 2
mlp_ratio: 4.0
num_register_tokens: 4
qk_norm: true
rope_freq: 100
init_values: 0.01
aa_order: [frame, global]
aa_block_size: 1
patch_embed: {kind: dinov2, embed_dim: 64, depth: 2, num_heads: 2, mlp_ratio: 4.0, num_register_tokens: 4,
              init_values: 1.0, interpolate_antialias: true, interpolate_offset: 0.0}
camera_head: {trunk_depth: 1, num_heads: 2, mlp_ratio: 4, init_values: 0.01}
dense_head: {features: 32, out_channels: [16, 32, 64, 64], intermediate_layer_idx: [0, 1, 2, 3]}
track_head: {features: 32, iters: 4, stride: 2, corr_levels: 4, corr_radius: 3, hidden_size: 64}
