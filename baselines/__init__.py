"""The paper's comparison models (Tables 1 and 2), one file per family.

| family (file)           | models                                   | paper            |
|-------------------------|------------------------------------------|------------------|
| `frame_cnn`             | `vgg19`, `resnet50`                      | Table 1 (a), (b) |
| `cnn_lstm`              | `vgg19_lstm`, `resnet50_lstm`            | Table 1 (c), (d) |
| `c3d_attention_lstm`    | `c3d_attention_lstm`                     | Table 1 (e), [19]|
| `densenet3d`            | `c3d_densenet3d`                         | Table 2          |
| `t3d`                   | `t3d_efficientnet_b0`, `t3d_resnet50`    | Table 2          |

Every factory follows the model contract (docs/architecture.md, "The model contract"):
`model(clip)` with `clip` a float tensor `(B, 3, T, H, W)` returns `(B,)` in (0, 1), the
normalised force of the clip's last frame. Every factory takes keyword arguments `window`
(T), `image_size` (H = W), `width` (a multiplier on every channel and hidden size; 1.0 is
the network as published) and `dropout` (before the regression layer), and refuses what it
cannot honour with a ValueError naming the model and the argument.

The pieces of that contract every model shares (how `width` turns into channel counts, how
arguments and clips are checked, how weights are initialised) live in `bench.contract`.
"""
