/* udp_echo.c - the reference for bench/bench_link.py: a UDP echo on 127.0.0.1 and a client
 * that times round trips of a 412-byte datagram (the link's size), blocking recv both ways.
 *   udp_echo serve PORT N        echo N datagrams, then exit
 *   udp_echo ping PORT N         N round trips, prints one round trip in ns per line
 */
#include <arpa/inet.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

int main(int argc, char **argv)
{
    struct sockaddr_in a = {.sin_family = AF_INET}, src;
    unsigned char buf[412] = {0};
    socklen_t sl = sizeof src;
    int fd = socket(AF_INET, SOCK_DGRAM, 0), n, i;
    if (argc != 4 || fd < 0)
        return 2;
    n = atoi(argv[3]);
    a.sin_port = htons((unsigned short)atoi(argv[2]));
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (!strcmp(argv[1], "serve")) {
        if (bind(fd, (struct sockaddr *)&a, sizeof a))
            return 1;
        for (i = 0; i < n; i++) {
            ssize_t r = recvfrom(fd, buf, sizeof buf, 0, (struct sockaddr *)&src, &sl);
            if (r > 0)
                sendto(fd, buf, (size_t)r, 0, (struct sockaddr *)&src, sl);
        }
        return 0;
    }
    for (i = 0; i < n; i++) {
        struct timespec t0, t1;
        clock_gettime(CLOCK_MONOTONIC, &t0);
        sendto(fd, buf, sizeof buf, 0, (struct sockaddr *)&a, sizeof a);
        if (recv(fd, buf, sizeof buf, 0) < 0)
            return 1;
        clock_gettime(CLOCK_MONOTONIC, &t1);
        printf("%lld\n",
               (long long)(t1.tv_sec - t0.tv_sec) * 1000000000LL + (t1.tv_nsec - t0.tv_nsec));
    }
    return 0;
}
