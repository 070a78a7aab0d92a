"""NDI Polaris (Combined API): codecs, the tracker driver over pyserial URLs, and an emulator."""
