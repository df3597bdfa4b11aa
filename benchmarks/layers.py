"""Where the default's extraction time goes: each of FEN's convolutions on the stride-4 lattice, in int8 as the
default runs them where bf16 is not native, and the pointwise head's two 1 x 1 convolutions over the whole grid in
float32 and in int8.

    python benchmarks/layers.py                      # the shipped default at 480x640, medians of 15 calls
    python benchmarks/layers.py --sizes 480x640 1200x1600 --weights parallax_m1

FEN's layers are the packed int8 convolutions of ``RDNFeature.from_pretrained(weights, int8=True)``
(``rdn_kornia.models.int8``; x86 only), each timed on the previous one's output, after the float32 first layer and its
rounding into uint8; the multiply-adds per second are those of the lattice's output pixels. The head's layers run on
the grid's ``(1, C, H_g, W_g)`` channels-last map (float32: the folded network's own modules; int8: oneDNN's
convolutions of the same shapes with random weights, timing only). ``torch.set_num_threads(--threads)``, one warm-up
call each, under ``torch.inference_mode()``, the image scikit-image's ``astronaut``.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch
from bench_common import astronaut, cpu_name, parse_size, seconds

from rdn_kornia import RDNFeature
from rdn_kornia.geometry import grid_shape
from rdn_kornia.models.fen import lattice_samples
from rdn_kornia.models.int8 import first_layer, pack
from rdn_kornia.weights import DEFAULT_WEIGHTS, PRETRAINED


def median_ms(call: Callable[[], object], repeats: int) -> float:
    """The median milliseconds of ``repeats`` calls after one warm-up call."""
    call()
    return 1000 * torch.tensor([seconds(call) for _ in range(repeats)]).median().item()


def int8_convolution(layer, features: torch.Tensor) -> torch.Tensor:
    """One packed layer of ``rdn_kornia.models.int8.pack`` on ``uint8`` features, as ``int8.run`` applies it."""
    return torch.ops.onednn.qconv2d_pointwise(
        features, layer.input_scale, layer.input_zero_point, layer.weight, layer.weight_scales,
        layer.weight_zero_points, layer.bias, layer.stride, layer.padding, layer.dilation, 1, layer.output_scale,
        layer.output_zero_point, layer.output_dtype, layer.attr, [], "",
    )  # fmt: skip


def fen_rows(feature: RDNFeature, image: torch.Tensor, repeats: int) -> list[tuple[str, float, float]]:
    """(layer, ms, G multiply-adds) of FEN's int8 lattice net."""
    fen = feature.descriptor.rdn.fen
    layers = pack(fen, fen.int8_ranges, lattice=True)
    rows, columns = grid_shape(*image.shape[-2:], 4)
    first = layers[0]
    standardized = fen._standardize(image).float().contiguous(memory_format=torch.channels_last)

    features = first_layer(first, standardized)
    macs = features.shape[-2] * features.shape[-1] * first.weight[0].numel() * first.weight.shape[0]
    table = [
        ("1 (float32, then rounded to uint8)", median_ms(lambda: first_layer(first, standardized), repeats), macs / 1e9)
    ]
    for index, layer in enumerate(layers[1:], 2):
        output = int8_convolution(layer, features)
        kernel = layer.weight_scales.numel() * features.shape[1] * (2 if index >= 7 else 3) ** 2
        macs = output.shape[-2] * output.shape[-1] * kernel
        table.append((f"{index}: {features.shape[1]} -> {output.shape[1]} channels, {tuple(output.shape[-2:])}",
                      median_ms(lambda layer=layer, features=features: int8_convolution(layer, features), repeats),
                      macs / 1e9))  # fmt: skip
        features = output
        if layer.crop:
            features = features[..., 1 : rows + 1, 1 : columns + 1].contiguous(memory_format=torch.channels_last)
    return table


def head_rows(feature: RDNFeature, image: torch.Tensor, repeats: int) -> list[tuple[str, float, float]]:
    """(layer, ms, G multiply-adds) of the fusion's two 1 x 1 convolutions over the grid, float32 and int8."""
    rdn = feature.descriptor.rdn
    first, second = rdn.hffm.fusion[0][0], rdn.hffm.fusion[1]
    lattice = lattice_samples(torch.zeros(1, 1, *image.shape[-2:]))
    grid = lattice.shape[-2:]
    inputs = torch.rand(1, first.in_channels, *grid).contiguous(memory_format=torch.channels_last)
    hidden = first(inputs)
    pixels = grid[0] * grid[1]
    macs = [
        pixels * first.in_channels * first.out_channels / 1e9,
        pixels * second.in_channels * second.out_channels / 1e9,
    ]
    table = [("head 1 x 1 (float32, + ReLU)", median_ms(lambda: first(inputs), repeats), macs[0]),
             ("head 1 x 1 (float32)", median_ms(lambda: second(hidden), repeats), macs[1])]  # fmt: skip
    quantized = torch.randint(0, 255, inputs.shape, dtype=torch.uint8).contiguous(memory_format=torch.channels_last)
    for conv, relu, index in ((first, True, 0), (second, False, 1)):
        weight = torch.randint(-63, 64, conv.weight.shape, dtype=torch.int8)
        scales = torch.full((conv.out_channels,), 0.01)
        zeros = torch.zeros(conv.out_channels, dtype=torch.long)
        packed = torch.ops.onednn.qconv_prepack(weight, scales, 0.01, 0, [1, 1], [0, 0], [1, 1], 1, None)
        source = (
            quantized if index == 0 else quantized[:, : conv.in_channels].contiguous(memory_format=torch.channels_last)
        )

        def call(source=source, packed=packed, scales=scales, zeros=zeros, conv=conv, relu=relu) -> torch.Tensor:
            return torch.ops.onednn.qconv2d_pointwise(
                source, 0.01, 0, packed, scales, zeros, conv.bias.float(), [1, 1], [0, 0], [1, 1], 1,
                0.05 if relu else 1.0, 0, None if relu else torch.float32, "relu" if relu else "none", [], "",
            )  # fmt: skip

        table.append((f"head 1 x 1 (int8{', + ReLU' if relu else ''}; random weights)", median_ms(call, repeats),
                      macs[index]))  # fmt: skip
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", type=parse_size, default=[(480, 640)])
    parser.add_argument("--weights", default=DEFAULT_WEIGHTS, choices=sorted(PRETRAINED))
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.repeats < 1 or args.threads < 1:
        parser.error("--repeats and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    feature = RDNFeature.from_pretrained(args.weights, int8=True)
    print(f"{args.weights!r}, {cpu_name()}, {args.threads} threads, medians of {args.repeats} calls")
    for height, width in args.sizes:
        image = astronaut(height, width)
        with torch.inference_mode():
            table = fen_rows(feature, image, args.repeats) + head_rows(feature, image, args.repeats)
        print(f"\n### {height}x{width}\n\n| layer | ms | G multiply-adds | G multiply-adds / s |\n|---|---|---|---|")
        for name, milliseconds, gmacs in table:
            print(f"| {name} | {milliseconds:.2f} | {gmacs:.3f} | {gmacs / milliseconds * 1000:.0f} |")
        fen_total = sum(row[1] for row in table[: len(table) - 4])
        print(f"\nFEN in all: {fen_total:.1f} ms; the head in float32: {table[-4][1] + table[-3][1]:.1f} ms, "
              f"in int8: {table[-2][1] + table[-1][1]:.1f} ms")  # fmt: skip


if __name__ == "__main__":
    main()
