import socket


def test_my_app_gets_every_frame(mocap_replay):
    replay = mocap_replay(speed=4)  # 1 s of the synthetic walk, 60 Hz, Calc over UDP, 4x speed
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as app:  # stands in for your app
        app.bind(replay.address)  # the replay starts once this port is bound
        app.settimeout(5)
        packets = [app.recv(65536) for _ in replay.frames]
    assert replay.wait_done()["frames_sent"] == len(packets) == 60
