"""Command-line entry points: ``vcmd`` (:mod:`.main`) and ``vcmctl`` (:mod:`.vcmctl`)."""
