"""``cage data``: write shard sets (synthetic, simulated, converted), the demonstrations' positions, and
``cage data inspect``."""

from __future__ import annotations


def data_main(argv: list[str]) -> int:
    from jsonargparse import CLI

    if argv and argv[0] == "inspect":
        return inspect_main(argv[1:])

    from cage.data.sources.folder import convert_folder
    from cage.data.sources.lerobot import convert_lerobot
    from cage.data.sources.rh20t import convert_rh20t
    from cage.data.sources.sim import generate
    from cage.data.sources.synthetic import write_synthetic
    from cage.evaluation.positions import demo_positions

    commands = {
        "synthetic": write_synthetic,
        "generate": generate,
        "positions": demo_positions,
        "convert": {"lerobot": convert_lerobot, "folder": convert_folder, "rh20t": convert_rh20t},
    }
    result = CLI(commands, args=argv, as_positional=False)
    if result is not None:
        print(result)
    return 0


def inspect_main(argv: list[str]) -> int:
    """``cage data inspect --shards DIR [--episodes [0,3]] [--policy POLICY] [--out DIR]``."""
    from jsonargparse import ArgumentParser

    from cage.data.inspect import format_inspection, inspect_shards

    parser = ArgumentParser(
        prog="cage data inspect",
        description="A shard set's summary and problems, and pictures of what the network receives from it.",
    )
    parser.add_function_arguments(inspect_shards)
    document = inspect_shards(**parser.parse_args(argv).as_dict())
    print(format_inspection(document))
    return 0
