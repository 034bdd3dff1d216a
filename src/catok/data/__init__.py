"""Episode data: formats, chunking, splits and the bundled Meta-World MT10 demonstrations."""

from .episodes import ChunkDataset, EpisodeData, split_episodes
from .npz import read_npz, write_npz
from .spec import BUNDLED, load_data

__all__ = ["BUNDLED", "ChunkDataset", "EpisodeData", "load_data", "read_npz", "split_episodes", "write_npz"]
