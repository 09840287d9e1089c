"""``docs/formats.md`` in code: the only reader and writer of each file gtkit exchanges.

One module per file family, each the single place its layout is spelled out:

* :mod:`.vocab` — the names every file uses: experiments, stages, frame/marker status values.
* :mod:`.recording` — a recording folder: run discovery, ``run.json``, ``timestamps.csv``.
* :mod:`.markers` — ``markers.parquet`` and its frame table: schemas, the path rule, the reader.
* :mod:`.table` — the training table (``dataset.parquet``): feature/target columns, the reader.
* :mod:`.stereo_yaml` — ``stereo.yaml`` (OpenCV FileStorage).

The modules import only the standard library, numpy and (inside functions) pyarrow, so any stage
can use them without pulling in another stage.
"""
