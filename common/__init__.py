"""What more than one service needs: config, frame stacks (later: wire, model, codecs)."""
