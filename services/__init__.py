"""Services of tfdueling and the `tfd` command that starts them."""
