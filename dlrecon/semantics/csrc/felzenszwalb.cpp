// Felzenszwalb-Huttenlocher graph segmentation on a pre-smoothed float image: the algorithm of OpenCV contrib's
// ximgproc GraphSegmentation on its 4-connected grid graph, without its comparison sort. The edge weights are
// non-negative floats, so their bit patterns order like unsigned integers, and three counting passes over 11-bit
// digits sort them (stable: equal weights keep raster order).
//
//   1. edges: every pixel to its right and lower neighbour, weight |f(p) - f(q)| (Euclidean over channels);
//   2. in increasing weight, join the components of p and q when the weight is at most both components'
//      thresholds (k at first); a joined component's threshold becomes weight + k / size;
//   3. in the same order, join across the edges not joined in 2 (and of weight > 0) while either component has
//      fewer than min_size pixels;
//   4. label the components 0..n-1 in the raster order of their first pixel.
//
// Plain C ABI (loaded with ctypes): no torch, no Python headers.

#include <cmath>
#include <cstdint>
#include <cstring>
#include <utility>
#include <vector>

namespace {

struct Forest {
    std::vector<int32_t> parent, size;
    explicit Forest(int n) : parent(n), size(n, 1) {
        for (int i = 0; i < n; ++i) parent[i] = i;
    }
    int find(int p) {
        int root = p;
        while (parent[root] != root) root = parent[root];
        while (parent[p] != root) {  // path compression
            const int next = parent[p];
            parent[p] = root;
            p = next;
        }
        return root;
    }
    int join(int a, int b) {  // roots a != b; the larger set's root stays
        if (size[a] < size[b]) std::swap(a, b);
        parent[b] = a;
        size[a] += size[b];
        return a;
    }
};

// sorts items (weight bits << 32 | edge) by their upper 32 bits, stable, in three 11-bit counting passes
void radix_sort(std::vector<uint64_t>& item) {
    const size_t m = item.size();
    std::vector<uint64_t> tmp(m);
    for (int shift = 32; shift < 64; shift += 11) {
        uint32_t count[2049] = {0};
        for (size_t i = 0; i < m; ++i) ++count[((item[i] >> shift) & 2047u) + 1];
        if (count[((item[0] >> shift) & 2047u) + 1] == m) continue;  // one digit value: nothing to move
        for (int d = 0; d < 2048; ++d) count[d + 1] += count[d];
        for (size_t i = 0; i < m; ++i) tmp[count[(item[i] >> shift) & 2047u]++] = item[i];
        item.swap(tmp);
    }
}

inline float weight_of(uint64_t item) {
    const uint32_t bits = static_cast<uint32_t>(item >> 32);
    float weight;
    std::memcpy(&weight, &bits, sizeof(float));
    return weight;
}

}  // namespace

// img float32 [h, w, channels] (contiguous); out int32 [h, w]; returns the number of regions
extern "C" int dl_felzenszwalb(const float* img, int h, int w, int channels, float k, int min_size, int32_t* out) {
    if (h <= 0 || w <= 0 || channels <= 0) return 0;
    const int n = h * w;
    // item: weight bits << 32 | edge, edge = 2 * pixel + (0: right neighbour, 1: lower neighbour)
    const size_t m = static_cast<size_t>(h) * (w - 1) + static_cast<size_t>(h - 1) * w;
    std::vector<uint64_t> item(m);
    auto make = [img, channels](int p, int q, uint32_t edge) {
        const float* a = img + static_cast<size_t>(p) * channels;
        const float* b = img + static_cast<size_t>(q) * channels;
        float sum = 0.f;
        for (int c = 0; c < channels; ++c) {
            const float d = a[c] - b[c];
            sum += d * d;
        }
        const float weight = std::sqrt(sum);
        uint32_t bits;
        std::memcpy(&bits, &weight, sizeof(float));  // >= 0: the bits order as unsigned integers
        return static_cast<uint64_t>(bits) << 32 | edge;
    };
    size_t pos = 0;
    for (int y = 0; y < h; ++y) {
        const bool down = y + 1 < h;
        for (int x = 0; x < w; ++x) {
            const int p = y * w + x;
            if (x + 1 < w) item[pos++] = make(p, p + 1, 2u * static_cast<uint32_t>(p));
            if (down) item[pos++] = make(p, p + w, 2u * static_cast<uint32_t>(p) + 1u);
        }
    }
    if (m) radix_sort(item);

    auto ends = [w](uint64_t it, int& p, int& q) {
        const uint32_t e = static_cast<uint32_t>(it);
        p = static_cast<int>(e >> 1);
        q = (e & 1u) ? p + w : p + 1;
    };
    Forest forest(n);
    std::vector<float> threshold(n, k);
    std::vector<uint8_t> joined(m, 0);  // by sorted position
    for (size_t r = 0; r < m; ++r) {
        int p, q;
        ends(item[r], p, q);
        const int a = forest.find(p), b = forest.find(q);
        if (a == b) continue;
        const float weight = weight_of(item[r]);
        if (weight <= threshold[a] && weight <= threshold[b]) {
            const int root = forest.join(a, b);
            threshold[root] = weight + k / static_cast<float>(forest.size[root]);
            joined[r] = 1;
        }
    }
    for (size_t r = 0; r < m; ++r) {
        if (joined[r] || (item[r] >> 32) == 0) continue;  // as OpenCV: a joined edge's weight is set to 0
        int p, q;
        ends(item[r], p, q);
        const int a = forest.find(p), b = forest.find(q);
        if (a != b && (forest.size[a] < min_size || forest.size[b] < min_size)) forest.join(a, b);
    }
    std::vector<int32_t> id(n, -1);
    int32_t next = 0;
    for (int p = 0; p < n; ++p) {
        const int root = forest.find(p);
        if (id[root] < 0) id[root] = next++;
        out[p] = id[root];
    }
    return next;
}
