"""The public API: keyword-only options, docstrings, version (after dm_pix's API test)."""

import inspect

import flash_jax

# The one positional parameter with a default that reads as part of the name:
# recall_at_n(correct, 5) is "Recall@5"; tcm_cdf(correct, taus) evaluates the CDF at taus.
POSITIONAL_DEFAULTS = {("recall_at_n", "n"), ("recall_table", "ns"), ("tcm_cdf", "taus")}


def _public_functions():
    for name in sorted(dir(flash_jax)):
        obj = getattr(flash_jax, name)
        if not name.startswith("_") and inspect.isfunction(obj):
            yield name, obj


def test_options_are_keyword_only():
    offenders = [
        (name, p.name)
        for name, fn in _public_functions()
        for p in inspect.signature(fn).parameters.values()
        if p.default is not inspect.Parameter.empty
        and p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD
        and (name, p.name) not in POSITIONAL_DEFAULTS
    ]
    assert offenders == [], f"options that should be keyword-only: {offenders}"


def test_every_public_function_and_class_is_documented():
    undocumented = [
        name
        for name in dir(flash_jax)
        if not name.startswith("_")
        and (
            inspect.isfunction(getattr(flash_jax, name))
            or inspect.isclass(getattr(flash_jax, name))
        )
        and not (inspect.getdoc(getattr(flash_jax, name)) or "").strip()
    ]
    assert undocumented == []


def test_version_comes_from_the_package_metadata():
    from importlib.metadata import version

    assert flash_jax.__version__ == version("flash-jax")


def test_every_index_has_the_one_interface():
    # FAISS's habit: every index is built by build(packed_refs, *, frame_size=...) and
    # searched by search(queries, *, k=None, rac=True) -> (indices, scores); nothing else
    # is an argument of search (layout options are fields fixed at build)
    indexes = [flash_jax.DenseIndex, flash_jax.TransposedIndex, flash_jax.HybridIndex]
    indexes.append(flash_jax.ShardedIndex)
    for cls in indexes:
        build = inspect.signature(cls.build).parameters
        assert list(build)[:1] == ["packed_refs"], cls
        assert build["frame_size"].kind is inspect.Parameter.KEYWORD_ONLY, cls
        assert build["frame_size"].default is None, cls
        search = inspect.signature(cls.search).parameters
        assert list(search) == ["self", "queries", "k", "rac"], cls
        for name, default in (("k", None), ("rac", True)):
            assert search[name].kind is inspect.Parameter.KEYWORD_ONLY, (cls, name)
            assert search[name].default is default, (cls, name)


def test_old_names_stay_importable():
    # the engine moved into flash_jax.search; the names users wrote keep working, except
    # the aliases of one concept under several names (issue 22), which are gone
    for old in ("PreparedRefs", "FlashDatabase", "CountDatabase", "PreparedCounts"):
        assert not hasattr(flash_jax, old) and not hasattr(flash_jax.search, old), old
    for name in (
        "flash_match", "prepare_refs", "flash_overlaps", "flash_scores", "transposed_match",
        "build_transposed_index", "shard_refs", "sharded_match", "ShardedRefs",
        "prefer_transposed", "HybridIndex", "TransposedIndex",
    ):  # fmt: skip
        assert getattr(flash_jax, name) is getattr(flash_jax.search, name), name
    assert not hasattr(flash_jax.HybridIndex, "match")  # one name: search
    assert not hasattr(flash_jax.ReferenceDatabase, "match")  # db.index().search
