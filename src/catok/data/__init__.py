"""Episode data: formats, chunking, splits and the bundled Meta-World MT10 demonstrations."""

from .episodes import ChunkDataset, EpisodeData, split_data, split_episodes
from .formats import FORMATS, detect_format, read_dataset, write_memmap
from .npz import read_npz, write_npz
from .spec import BUNDLED, load_data, parse_spec

__all__ = ["BUNDLED", "FORMATS", "ChunkDataset", "EpisodeData", "detect_format", "load_data", "parse_spec",
           "read_dataset", "read_npz", "split_data", "split_episodes", "write_memmap", "write_npz"]
