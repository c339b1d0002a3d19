"""KPConv ops, layers and KPCNN: subsampling, neighbour lists, invariance to point order, batching, learning."""

import numpy as np
import pytest
import torch

from dpcr_ros.kpconv import ops
from dpcr_ros.kpconv.kpcnn import KPCNN, KPCNNConfig, cloud_pyramid, collate, count_parameters, prepare_merged, \
    prepare_tagged
from dpcr_ros.kpconv.layers import KPConv, global_average, kernel_influence, kernel_points, max_pool

torch.set_num_threads(1)

TINY = KPCNNConfig(first_cell_m=0.1, widths=(8, 16, 32), head_width=16, neighbour_caps=(24, 24, 24))


def corner_scene(rng: np.random.Generator, points_per_plane: int = 300, size_m: float = 1.5) -> np.ndarray:
    """Three orthogonal planes meeting in a corner (floor and two walls), with a little noise; metres."""
    planes = []
    for axis in range(3):
        plane = rng.uniform(0.0, size_m, size=(points_per_plane, 3))
        plane[:, axis] = rng.normal(0.0, 0.003, points_per_plane)
        planes.append(plane)
    return np.concatenate(planes)


def merged_sample(rng, shift_m: float = 0.0, points_per_plane: int = 300):
    """A merged cloud of two noisy views of the same corner; the source part moved by ``shift_m`` along x."""
    source = corner_scene(rng, points_per_plane) + np.array([shift_m, 0.0, 0.0])
    target = corner_scene(rng, points_per_plane)
    points = np.concatenate([source, target])
    tags = np.concatenate([np.ones(len(source), np.uint8), np.zeros(len(target), np.uint8)])
    return points, tags


def test_kernel_points_are_fifteen_fixed_points_inside_the_conv_radius():
    kernel = kernel_points(0.25)
    assert kernel.shape == (15, 3)
    assert np.allclose(kernel[0], 0.0)
    assert np.all(np.linalg.norm(kernel, axis=1) <= 0.25)
    assert np.array_equal(kernel, kernel_points(0.25))  # deterministic, no seed
    assert np.allclose(kernel.mean(axis=0), 0.0, atol=1e-6)  # no preferred direction


def test_grid_subsample_keeps_one_barycentre_per_occupied_cell(rng):
    points = rng.uniform(0.0, 1.0, size=(2000, 3))
    subsampled, cells = ops.grid_subsample(points, 0.25)
    keys = np.floor(points / 0.25).astype(int)
    assert len(subsampled) == len(np.unique(keys, axis=0))
    for cell in range(0, len(subsampled), 7):
        assert np.allclose(subsampled[cell], points[cells == cell].mean(axis=0))
    shuffled, _ = ops.grid_subsample(points[rng.permutation(len(points))], 0.25)
    assert np.allclose(np.sort(shuffled, axis=0), np.sort(subsampled, axis=0))


def test_neighbour_index_returns_nearest_first_within_radius_with_missing_padding(rng):
    supports = rng.uniform(0.0, 1.0, size=(500, 3))
    queries = rng.uniform(0.0, 1.0, size=(50, 3))
    distances, indices = ops.NeighbourIndex(supports, 0.15).query(queries, 10)
    assert indices.shape == (50, 10)
    for q in range(50):
        true = np.linalg.norm(supports - queries[q], axis=1)
        inside = np.sort(true[true <= 0.15])[:10]
        found = indices[q][indices[q] != ops.MISSING]
        assert np.allclose(np.sort(true[found]), inside)
        assert np.allclose(distances[q][indices[q] != ops.MISSING], true[found])
        assert np.all(np.isinf(distances[q][indices[q] == ops.MISSING]))
        assert np.all(np.diff(distances[q][np.isfinite(distances[q])]) >= 0)
    empty_distances, empty_indices = ops.NeighbourIndex(np.zeros((0, 3)), 0.15).query(queries, 10)
    assert np.all(empty_indices == ops.MISSING) and np.all(np.isinf(empty_distances))


def test_kpconv_computes_its_definition(rng):
    """out(x) = sum_h sum_k max(0, 1 - ||y_h - x - k_k|| / sigma) f(y_h) W_k over the neighbours y_h of x, written
    out term by term here, against the chunked, augmented-matmul implementation."""
    torch.manual_seed(0)
    conv = KPConv(3, 5, radius=0.25, sigma=0.12)
    supports = rng.uniform(0.0, 0.6, size=(200, 3))
    features = torch.randn(200, 3, dtype=torch.float64)
    _, lists = ops.NeighbourIndex(supports, 0.25).query(supports[:40], 30)
    neighbours = torch.from_numpy(np.where(lists == ops.MISSING, 200, lists))
    queries, points = torch.from_numpy(supports[:40]).float(), torch.from_numpy(supports).float()
    result = conv(kernel_influence(queries, points, neighbours, conv.kernel, conv.sigma, chunk_rows=7),
                  features.float())
    kernel, weights = conv.kernel.double().numpy(), conv.weights.detach().double().numpy()
    expected = np.zeros((40, 5))
    for m in range(40):
        for h in lists[m][lists[m] != ops.MISSING]:
            offset = supports[h] - supports[m]
            for k in range(len(kernel)):
                influence = max(0.0, 1.0 - np.linalg.norm(offset - kernel[k]) / conv.sigma)
                expected[m] += influence * features[h].numpy() @ weights[k]
    assert np.allclose(result.detach().numpy(), expected, atol=1e-4)
    assert np.abs(expected).max() > 0.1


def test_kpconv_output_is_invariant_to_point_and_neighbour_order(rng):
    torch.manual_seed(0)
    conv = KPConv(4, 6, radius=0.25, sigma=0.12)
    supports = rng.uniform(0.0, 1.0, size=(400, 3))
    features = torch.randn(400, 4)
    _, lists = ops.NeighbourIndex(supports, 0.25).query(supports[:30], 20)
    neighbours = torch.from_numpy(np.where(lists == ops.MISSING, 400, lists))
    queries = torch.from_numpy(supports[:30]).float()
    points = torch.from_numpy(supports).float()
    reference = conv(conv.influence(queries, points, neighbours), features)
    permutation = rng.permutation(400)
    inverse = np.argsort(permutation)  # new row of every old point
    renamed = torch.from_numpy(np.where(lists == ops.MISSING, 400, inverse[np.maximum(lists, 0)]))
    renamed = renamed[:, torch.randperm(renamed.shape[1])]  # neighbour order shuffled as well
    moved_points, moved_features = points[permutation], features[permutation]
    result = conv(conv.influence(queries, moved_points, renamed), moved_features)
    assert torch.allclose(result, reference, atol=1e-5)
    assert reference.abs().max() > 0  # the convolution actually saw its neighbours


def test_chunked_influence_gives_the_same_convolution_and_gradients_as_one_chunk(rng):
    torch.manual_seed(0)
    conv = KPConv(4, 6, radius=0.25, sigma=0.12)
    supports = rng.uniform(0.0, 1.0, size=(300, 3))
    _, lists = ops.NeighbourIndex(supports, 0.25).query(supports[:90], 24)  # lists of very different lengths
    neighbours = torch.from_numpy(np.where(lists == ops.MISSING, 300, lists))
    queries, points = torch.from_numpy(supports[:90]).float(), torch.from_numpy(supports).float()
    outputs, gradients = [], []
    for chunk_rows in (0, 7):  # one chunk (as on a GPU) vs 13 chunks of queries sorted by list length
        features = torch.randn(300, 4, generator=torch.Generator().manual_seed(1), requires_grad=True)
        neighbourhood = kernel_influence(queries, points, neighbours, conv.kernel, conv.sigma, chunk_rows)
        assert len(neighbourhood.influence) == (1 if chunk_rows == 0 else 13)
        output = conv(neighbourhood, features)
        output.square().sum().backward()
        outputs.append(output.detach())
        gradients.append((features.grad, conv.weights.grad.clone()))
        conv.weights.grad = None
    assert torch.allclose(outputs[0], outputs[1], atol=1e-5) and outputs[0].abs().max() > 0
    assert torch.allclose(gradients[0][0], gradients[1][0], atol=1e-4)
    assert torch.allclose(gradients[0][1], gradients[1][1], atol=1e-4)


def test_shadow_neighbours_contribute_nothing(rng):
    torch.manual_seed(0)
    conv = KPConv(3, 5, radius=0.25, sigma=0.12)
    points = torch.from_numpy(rng.uniform(0.0, 0.2, size=(10, 3))).float()
    features = torch.randn(10, 3)
    neighbours = torch.arange(10).repeat(10, 1)
    padded = torch.cat([neighbours, torch.full((10, 7), 10)], dim=1)  # seven shadow columns
    assert torch.allclose(conv(conv.influence(points, points, neighbours), features),
                          conv(conv.influence(points, points, padded), features), atol=1e-6)
    assert torch.equal(max_pool(features, padded), features.max(dim=0).values.expand(10, 3))


def test_global_average_is_the_mean_of_each_cloud():
    features = torch.arange(12, dtype=torch.float32).reshape(6, 2)
    averages = global_average(features, torch.tensor([2, 4]))
    assert torch.allclose(averages, torch.stack([features[:2].mean(0), features[2:].mean(0)]))


def test_kpcnn_scores_a_cloud_alone_or_in_a_batch_identically(rng):
    torch.manual_seed(0)
    network = KPCNN(TINY).eval()
    clouds = [prepare_tagged(*merged_sample(rng, shift), TINY) for shift in (0.0, 0.4, 1.0)]
    with torch.no_grad():
        alone = torch.cat([network(collate([cloud])) for cloud in clouds])
        together = network(collate(clouds))
        reordered = network(collate(clouds[::-1])).flip(0)
    assert torch.allclose(alone, together, atol=1e-5)
    assert torch.allclose(alone, reordered, atol=1e-5)


def test_kpcnn_output_is_invariant_to_the_order_of_input_points(rng):
    torch.manual_seed(0)
    network = KPCNN(TINY).eval()
    points, tags = merged_sample(rng, 0.3)
    permutation = rng.permutation(len(points))
    with torch.no_grad():
        reference = network(collate([prepare_tagged(points, tags, TINY)]))
        shuffled = network(collate([prepare_tagged(points[permutation], tags[permutation], TINY)]))
    assert torch.allclose(reference, shuffled, atol=1e-4)


def test_the_merged_levels_are_the_union_of_each_parts_own_subsampling(rng):
    points, tags = merged_sample(rng, 0.05)
    prepared = prepare_tagged(points, tags, TINY)
    source_levels = cloud_pyramid(points[tags == 1], TINY)
    target_levels = cloud_pyramid(points[tags == 0], TINY)
    for level in range(TINY.num_levels):
        expected = np.concatenate([source_levels[level], target_levels[level]]).astype(np.float32)
        assert np.array_equal(prepared.points[level], expected)
    assert prepared.tags.sum() == len(source_levels[0])


def test_kpcnn_trains_to_near_zero_loss_on_a_tiny_separable_set(rng):
    torch.manual_seed(0)
    network = KPCNN(TINY)
    samples = [prepare_tagged(*merged_sample(rng, shift, points_per_plane=120), TINY, label=int(shift == 0.0))
               for shift in (0.0, 0.0, 0.0, 0.0, 0.6, 0.8, 1.0, 1.2)]
    batch = collate(samples)
    targets = 1 - batch.labels  # class 0 = correct
    optimiser = torch.optim.Adam(network.parameters(), lr=1e-2)
    for _ in range(40):
        optimiser.zero_grad()
        loss = torch.nn.functional.cross_entropy(network(batch), targets)
        loss.backward()
        optimiser.step()
    assert loss.item() < 0.05
    network.eval()
    with torch.no_grad():
        assert torch.equal(network(batch).argmax(1), targets)


def test_the_papers_network_is_expressible():
    config = KPCNNConfig.paper()
    network = KPCNN(config)
    assert config.first_cell_m == 0.05 and config.widths == (64, 128, 256, 512, 1024)
    assert 5_000_000 < count_parameters(network) < 9_000_000  # ALGORITHMS.md: about 6 M
    assert KPCNNConfig.from_dict(config.to_dict()) == config


def test_config_rejects_a_cap_per_level_mismatch():
    with pytest.raises(ValueError, match="one neighbour cap per level"):
        KPCNNConfig(widths=(8, 16), neighbour_caps=(10,))


def test_a_batch_searched_at_once_equals_collating_each_merged_cloud(rng):
    from dpcr_ros.kpconv.kpcnn import collate_merged

    config = KPCNNConfig(first_cell_m=0.1, widths=(8, 16, 32), head_width=16, neighbour_caps=(12, 12, 12))
    # clouds of different sizes and places, overlapping one another in space (as hypotheses of one pair do)
    clouds = [[cloud_pyramid(rng.uniform(-1.0, 1.0, size=(n, 3)) + offset, config) for n, offset in parts]
              for parts in (((600, 0.0), (500, 0.3)), ((300, 0.1), (0, 0.0)), ((800, -0.5), (400, 0.0)))]
    joint = collate_merged(clouds, [1, 0], config, labels=[1, 0, 1])
    each = collate([prepare_merged(parts, [1, 0], config, label) for parts, label in zip(clouds, (1, 0, 1))])
    for level in range(config.num_levels):
        assert torch.equal(joint.points[level], each.points[level])
        assert torch.equal(joint.lengths[level], each.lengths[level])
        lists = [(joint.neighbours[level], each.neighbours[level])]
        if level + 1 < config.num_levels:
            lists.append((joint.pools[level], each.pools[level]))
        for ours, reference in lists:  # the same neighbour set per row (order and padding width may differ)
            shadow = len(joint.points[level])
            as_sets = lambda rows: [set(row[row != shadow].tolist()) for row in rows]  # noqa: E731
            assert as_sets(ours) == as_sets(reference)
    assert torch.equal(joint.features, each.features) and torch.equal(joint.labels, each.labels)


def test_prepare_merged_handles_an_empty_part(rng):
    target = corner_scene(rng)
    prepared = prepare_merged([cloud_pyramid(np.zeros((0, 3)), TINY), cloud_pyramid(target, TINY)], [1, 0], TINY)
    with torch.no_grad():
        logits = KPCNN(TINY).eval()(collate([prepared]))
    assert torch.all(torch.isfinite(logits))
