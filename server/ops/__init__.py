"""Operations: the Zenoh router, access-controlled configurations (configs/)."""
