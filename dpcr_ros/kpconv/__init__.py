"""KPConv in pure PyTorch + scipy (no compiled extension): ops (grid subsampling, radius neighbours), layers, KPCNN."""

from dpcr_ros.kpconv.kpcnn import KPCNN, KPCNNBatch, KPCNNConfig, PreparedCloud, collate, prepare_merged, prepare_tagged

__all__ = ["KPCNN", "KPCNNBatch", "KPCNNConfig", "PreparedCloud", "collate", "prepare_merged", "prepare_tagged"]
