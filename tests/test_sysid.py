"""LTV identification from Arrow snapshots recovers a known linear system; schema round trips."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pyarrow.parquet as pq
import pytest

from roilqr_dist.errors import RoilqrError
from roilqr_dist.rollouts import snapshot_schema, snapshots_to_arrow
from roilqr_dist.sysid import identify, snapshot_arrays

P, NU, T = 5, 3, 6


def known_system(seed: int = 0):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((T, P, P))
    b = rng.standard_normal((T, P, NU))
    return a, b


def noise_free_batch(a, b, pairs, seed: int = 1) -> pa.RecordBatch:
    """pairs[t] rows at each t: random (d_alpha, d_u), d_alpha_next = A_t d_alpha + B_t d_u."""
    rng = np.random.default_rng(seed)
    t_col, pair_col, da_col, du_col, dy_col = [], [], [], [], []
    for t, n in enumerate(pairs):
        da = rng.standard_normal((n, P)) * 1e-2
        du = rng.standard_normal((n, NU)) * 1e-2
        t_col.append(np.full(n, t, dtype=np.int32))
        pair_col.append(np.arange(n, dtype=np.int32))
        da_col.append(da)
        du_col.append(du)
        dy_col.append(da @ a[t].T + du @ b[t].T)
    return snapshots_to_arrow(P, NU, t_col, pair_col, da_col, du_col, dy_col)


def test_batch_has_the_snapshot_schema():
    a, b = known_system()
    batch = noise_free_batch(a, b, [P + NU + 2] * T)
    assert batch.schema.equals(snapshot_schema(P, NU), check_metadata=True)
    assert batch.num_rows == T * (P + NU + 2)
    assert batch.schema.metadata[b"p"] == str(P).encode()
    assert batch.schema.metadata[b"n_u"] == str(NU).encode()


@pytest.mark.parametrize("n_pairs", [P + NU, P + NU + 7])
def test_identify_recovers_known_system(n_pairs):
    a, b = known_system()
    a_hat, b_hat = identify(noise_free_batch(a, b, [n_pairs] * T), T)
    assert a_hat.shape == (T, P, P) and b_hat.shape == (T, P, NU)
    np.testing.assert_allclose(a_hat, a, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b_hat, b, rtol=0, atol=1e-10)


def test_identify_with_different_pair_counts_per_step():
    a, b = known_system(seed=3)
    a_hat, b_hat = identify(noise_free_batch(a, b, [P + NU, P + NU + 1, 20, P + NU, 11, 9]), T)
    np.testing.assert_allclose(a_hat, a, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b_hat, b, rtol=0, atol=1e-10)


def test_shuffled_rows_and_chunked_tables_give_the_same_result():
    a, b = known_system(seed=4)
    batch = noise_free_batch(a, b, [P + NU + 3] * T)
    reference = identify(batch, T)
    rng = np.random.default_rng(5)
    for _ in range(3):
        shuffled = batch.take(pa.array(rng.permutation(batch.num_rows)))
        got = identify(shuffled, T)
        assert np.array_equal(got[0], reference[0]) and np.array_equal(got[1], reference[1])
    # the same rows arriving as several chunks (one per worker), in any order
    perm = rng.permutation(batch.num_rows)
    chunks = [batch.take(pa.array(perm[i : i + 10])) for i in range(0, batch.num_rows, 10)]
    got = identify(pa.Table.from_batches(chunks[::-1]), T)
    assert np.array_equal(got[0], reference[0]) and np.array_equal(got[1], reference[1])


def test_snapshot_arrays_sorts_by_t_then_pair():
    a, b = known_system()
    batch = noise_free_batch(a, b, [P + NU] * T)
    perm = np.random.default_rng(6).permutation(batch.num_rows)
    data = snapshot_arrays(batch.take(pa.array(perm)))
    keys = list(zip(data["t"].tolist(), data["pair"].tolist(), strict=True))
    assert keys == sorted(keys)
    # rows stay intact: d_alpha_next still matches its own d_alpha, d_u
    for t in range(T):
        rows = data["t"] == t
        want = data["d_alpha"][rows] @ a[t].T + data["d_u"][rows] @ b[t].T
        np.testing.assert_allclose(data["d_alpha_next"][rows], want, rtol=0, atol=1e-15)


def test_too_few_pairs_raise_a_clear_error():
    a, b = known_system()
    counts = [P + NU] * T
    counts[2] = P + NU - 1
    with pytest.raises(RoilqrError) as info:
        identify(noise_free_batch(a, b, counts), T)
    msg = str(info.value)
    assert f"p + n_u = {P + NU}" in msg and "pairs" in msg
    assert str(counts) in msg


def test_a_missing_step_raises():
    a, b = known_system()
    with pytest.raises(RoilqrError, match="pairs"):
        identify(noise_free_batch(a, b, [P + NU] * (T - 1)), T)  # no rows for t = T-1


def test_arrow_ipc_stream_round_trip(tmp_path):
    a, b = known_system()
    batch = noise_free_batch(a, b, [P + NU + 1] * T)
    path = tmp_path / "snaps.arrows"
    with pa.OSFile(str(path), "wb") as sink, ipc.new_stream(sink, batch.schema) as writer:
        writer.write_batch(batch)
    with pa.OSFile(str(path), "rb") as source:
        reader = ipc.open_stream(source)
        back = reader.read_all()
    assert back.schema.equals(snapshot_schema(P, NU), check_metadata=True)
    assert back.equals(pa.Table.from_batches([batch]), check_metadata=True)
    got, want = identify(back, T), identify(batch, T)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_parquet_round_trip(tmp_path):
    """Parquet keeps names, types, nullability and metadata.

    By default pyarrow writes Parquet-compliant list children, so the
    fixed_size_list child field comes back named ``element`` instead of
    ``item``: the data and the metadata are identical, the child name is not.
    Writing with use_compliant_nested_type=False round-trips the schema exactly.
    """
    a, b = known_system()
    table = pa.Table.from_batches([noise_free_batch(a, b, [P + NU + 1] * T)])
    schema = snapshot_schema(P, NU)
    want = identify(table, T)

    exact = tmp_path / "exact.parquet"
    pq.write_table(table, exact, use_compliant_nested_type=False)
    back = pq.read_table(exact)
    assert back.schema.equals(schema, check_metadata=True)
    assert back.equals(table, check_metadata=True)

    compliant = tmp_path / "compliant.parquet"
    pq.write_table(table, compliant)
    back2 = pq.read_table(compliant)
    assert back2.schema.metadata == schema.metadata
    assert [
        (f.name, f.nullable, f.type.list_size if pa.types.is_fixed_size_list(f.type) else None) for f in back2.schema
    ] == [(f.name, f.nullable, f.type.list_size if pa.types.is_fixed_size_list(f.type) else None) for f in schema]
    assert back2.cast(schema).equals(table, check_metadata=True)

    for got in (identify(back, T), identify(back2, T)):
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
