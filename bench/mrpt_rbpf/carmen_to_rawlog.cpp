// carmen_to_rawlog: a CARMEN laser log (GMapping "corrected" FLASER lines) to an MRPT rawlog
// of (CActionCollection with a CActionRobotMovement2D, CSensoryFrame with one
// CObservation2DRangeScan) pairs, the input `rbpf-slam` reads. MRPT's own `carmen2rawlog`
// writes a rawlog that makes rbpf-slam 2.5.8 crash, hence this converter.
//
// The odometry is made exactly as in the Rust loader (agent/src/datasets/carmen.rs), so both
// SLAM implementations get the same noisy odometry, bit for bit:
//   - the increment between consecutive corrected laser poses, as (rot1, trans, rot2) of
//     Probabilistic Robotics Table 5.6, with backwards motion flipped (|rot1| <= pi/2,
//     trans < 0) -- `odometry_increment`;
//   - noise: rot1 -= s1*n1, trans -= s2*n2, rot2 -= s3*n3 with
//     s1^2 = a1 rot1^2 + a2 trans^2, s2^2 = a3 trans^2 + a4 (rot1^2 + rot2^2),
//     s3^2 = a1 rot2^2 + a2 trans^2, evaluated at the true increment;
//   - n1, n2, n3: Box-Muller (cosine branch) from a ChaCha8 stream seeded like Rust's
//     `rand_chacha::ChaCha8Rng::seed_from_u64(seed)` (PCG32-expanded key, counter 0,
//     stream 0), two u64 draws per normal: u1 = 1 - (k1 >> 11) 2^-53, u2 = (k2 >> 11) 2^-53,
//     n = sqrt(-2 ln u1) cos(2 pi u2).
// The rawlog gets the SE(2) increment (trans cos rot1, trans sin rot1, rot1 + rot2).
//
// Build: see run.sh (g++ -std=c++17 -O2, the MRPT 2.5 module include dirs, -lmrpt-obs ...).
// Usage: carmen_to_rawlog [options] IN.log OUT.rawlog
//   --seed N            noise seed (default 1)
//   --alpha a1,a2,a3,a4 Table 5.6 alphas (default 0.0025,0.0001,0.0025,0.0001 =
//                       carmen.rs DEFAULT_ODOMETRY_ALPHA)
//   --max-scans N       convert only the first N scans (default: all)
//   --dump-odometry F   write "i rot1 trans rot2 bits(rot1) bits(trans) bits(rot2)" per increment
//   --ground-truth F    write "i t x y theta" of the corrected pose per scan (the reference)

#include <mrpt/io/CFileGZOutputStream.h>
#include <mrpt/obs/CActionCollection.h>
#include <mrpt/obs/CActionRobotMovement2D.h>
#include <mrpt/obs/CObservation2DRangeScan.h>
#include <mrpt/obs/CSensoryFrame.h>
#include <mrpt/poses/CPose2D.h>
#include <mrpt/poses/CPose3D.h>
#include <mrpt/serialization/CArchive.h>
#include <mrpt/system/datetime.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

namespace
{
constexpr double kPi = 3.141592653589793;  // std::f64::consts::PI
constexpr double kTau = 6.283185307179586;  // std::f64::consts::TAU
constexpr float kNoReturnMarginM = 0.25f;  // carmen.rs NO_RETURN_MARGIN_M

// --- the same arithmetic as fleetmap_slam::wrap_angle --------------------------------------
double rem_euclid(double x, double y)
{
	const double r = std::fmod(x, y);
	return r < 0.0 ? r + std::fabs(y) : r;
}
double wrap_angle(double a)
{
	double w = rem_euclid(a + kPi, 2.0 * kPi) - kPi;
	if (w >= kPi) w -= 2.0 * kPi;
	return w;
}

// --- rand_chacha 0.9 ChaCha8Rng, next_u64 only ---------------------------------------------
class ChaCha8
{
   public:
	explicit ChaCha8(uint64_t seed)
	{
		// rand_core 0.9 SeedableRng::seed_from_u64: PCG32 fills the 32-byte seed.
		uint64_t state = seed;
		for (uint32_t& k : key_)
		{
			state = state * 6364136223846793005ULL + 11634580027462260723ULL;
			const uint32_t xorshifted = static_cast<uint32_t>(((state >> 18) ^ state) >> 27);
			const uint32_t rot = static_cast<uint32_t>(state >> 59);
			k = (xorshifted >> rot) | (xorshifted << ((32 - rot) & 31));
		}
	}
	uint64_t next_u64()
	{
		const uint64_t lo = next_u32();
		const uint64_t hi = next_u32();
		return (hi << 32) | lo;
	}

   private:
	static uint32_t rotl(uint32_t x, int n) { return (x << n) | (x >> (32 - n)); }
	static void quarter(uint32_t* x, int a, int b, int c, int d)
	{
		x[a] += x[b];
		x[d] = rotl(x[d] ^ x[a], 16);
		x[c] += x[d];
		x[b] = rotl(x[b] ^ x[c], 12);
		x[a] += x[b];
		x[d] = rotl(x[d] ^ x[a], 8);
		x[c] += x[d];
		x[b] = rotl(x[b] ^ x[c], 7);
	}
	uint32_t next_u32()
	{
		if (index_ == 16) refill();
		return block_[index_++];
	}
	void refill()
	{
		uint32_t input[16] = {0x61707865, 0x3320646e, 0x79622d32, 0x6b206574};
		std::copy(key_, key_ + 8, input + 4);
		input[12] = static_cast<uint32_t>(counter_);
		input[13] = static_cast<uint32_t>(counter_ >> 32);
		input[14] = input[15] = 0;  // stream 0
		uint32_t x[16];
		std::copy(input, input + 16, x);
		for (int round = 0; round < 8; round += 2)
		{
			quarter(x, 0, 4, 8, 12);
			quarter(x, 1, 5, 9, 13);
			quarter(x, 2, 6, 10, 14);
			quarter(x, 3, 7, 11, 15);
			quarter(x, 0, 5, 10, 15);
			quarter(x, 1, 6, 11, 12);
			quarter(x, 2, 7, 8, 13);
			quarter(x, 3, 4, 9, 14);
		}
		for (int i = 0; i < 16; i++) block_[i] = x[i] + input[i];
		counter_++;
		index_ = 0;
	}
	uint32_t key_[8];
	uint64_t counter_ = 0;
	uint32_t block_[16];
	int index_ = 16;
};

double standard_normal(ChaCha8& rng)
{
	const double unit = 1.0 / static_cast<double>(1ULL << 53);
	const double u1 = 1.0 - static_cast<double>(rng.next_u64() >> 11) * unit;
	const double u2 = static_cast<double>(rng.next_u64() >> 11) * unit;
	return std::sqrt(-2.0 * std::log(u1)) * std::cos(kTau * u2);
}

struct Pose
{
	double x, y, theta;
};
struct Increment
{
	double rot1, trans, rot2;
};

Increment odometry_increment(const Pose& from, const Pose& to)
{
	const double dx = to.x - from.x, dy = to.y - from.y;
	const double distance = std::hypot(dx, dy);
	const double turn = wrap_angle(to.theta - from.theta);
	if (distance == 0.0) return {0.0, 0.0, turn};
	const double direction = wrap_angle(std::atan2(dy, dx) - from.theta);
	double rot1 = direction, trans = distance;
	if (std::fabs(direction) > kPi / 2.0)
	{
		rot1 = wrap_angle(direction - kPi);
		trans = -distance;
	}
	return {rot1, trans, wrap_angle(turn - rot1)};
}

Increment sample(const Increment& u, const double alpha[4], ChaCha8& rng)
{
	const double r1 = u.rot1 * u.rot1, t = u.trans * u.trans, r2 = u.rot2 * u.rot2;
	const double s_rot1 = std::sqrt(alpha[0] * r1 + alpha[1] * t);
	const double s_trans = std::sqrt(alpha[2] * t + alpha[3] * (r1 + r2));
	const double s_rot2 = std::sqrt(alpha[0] * r2 + alpha[1] * t);
	Increment n;
	n.rot1 = u.rot1 - s_rot1 * standard_normal(rng);
	n.trans = u.trans - s_trans * standard_normal(rng);
	n.rot2 = u.rot2 - s_rot2 * standard_normal(rng);
	return n;
}

struct Scan
{
	size_t line;
	double t_s;
	Pose pose;
	std::vector<float> ranges;
	double step_rad;
};

[[noreturn]] void fail(const std::string& where, const std::string& why)
{
	std::cerr << where << ": " << why << "\n";
	std::exit(1);
}

// A range reading as f32, rounded directly from the decimal text like Rust's `str::parse::<f32>`.
float range_value(const std::string& token, const std::string& where)
{
	errno = 0;
	char* end = nullptr;
	const float v = std::strtof(token.c_str(), &end);
	if (end == token.c_str() || *end != '\0' || errno == ERANGE)
		fail(where, "range: \"" + token + "\" is not a number");
	if (!std::isfinite(v)) fail(where, "range: non-finite value \"" + token + "\"");
	if (v < 0) fail(where, "negative range");
	return v;
}

double number(const std::string& token, const std::string& where, const char* name)
{
	errno = 0;
	char* end = nullptr;
	const double v = std::strtod(token.c_str(), &end);
	if (end == token.c_str() || *end != '\0' || errno == ERANGE)
		fail(where, std::string(name) + ": \"" + token + "\" is not a number");
	if (!std::isfinite(v)) fail(where, std::string(name) + ": non-finite value \"" + token + "\"");
	return v;
}

// Reads the FLASER lines (the Rust loader is the validator of record; this checks the fields
// it uses and stops at the first problem).
std::vector<Scan> read_carmen(const std::string& path, size_t max_scans)
{
	std::ifstream in(path);
	if (!in) fail(path, "cannot open");
	std::vector<Scan> scans;
	std::string text;
	size_t line = 0;
	while (std::getline(in, text) && scans.size() < max_scans)
	{
		line++;
		if (!text.empty() && text.back() == '\r') text.pop_back();
		std::istringstream fields(text);
		std::vector<std::string> tok;
		for (std::string s; fields >> s;) tok.push_back(s);
		if (tok.empty() || tok[0][0] == '#') continue;
		const std::string where = path + ":" + std::to_string(line);
		if (tok[0] == "ROBOTLASER1") fail(where, "ROBOTLASER1 is not supported by this converter");
		if (tok[0] != "FLASER") continue;
		if (tok.size() < 2) fail(where, "FLASER without beam count");
		const int n = static_cast<int>(number(tok[1], where, "beam count"));
		double step = 0;
		if (n == 180 || n == 181) step = kPi / 180.0;
		else if (n == 360 || n == 361) step = kPi / 360.0;
		else fail(where, "FLASER beam count " + tok[1] + " has no known geometry");
		if (tok.size() != static_cast<size_t>(n) + 11)
			fail(where, "FLASER declares " + tok[1] + " beams, so it needs " + std::to_string(n + 11) +
							" fields, found " + std::to_string(tok.size()));
		Scan s;
		s.line = line;
		s.step_rad = step;
		for (int i = 0; i < n; i++) s.ranges.push_back(range_value(tok[2 + i], where));
		s.pose = {number(tok[n + 2], where, "x"), number(tok[n + 3], where, "y"),
				  wrap_angle(number(tok[n + 4], where, "theta"))};
		s.t_s = number(tok[n + 8], where, "ipc_timestamp");
		if (!scans.empty()) s.t_s = std::max(s.t_s, scans.back().t_s);
		scans.push_back(std::move(s));
	}
	if (scans.empty()) fail(path, "no FLASER scans");
	return scans;
}

void usage()
{
	std::cerr << "usage: carmen_to_rawlog [--seed N] [--alpha a1,a2,a3,a4] [--max-scans N]\n"
				 "                        [--dump-odometry FILE] [--ground-truth FILE] IN.log OUT.rawlog\n";
	std::exit(2);
}
}  // namespace

int main(int argc, char** argv)
{
	uint64_t seed = 1;
	double alpha[4] = {0.0025, 0.0001, 0.0025, 0.0001};
	size_t max_scans = static_cast<size_t>(-1);
	std::string dump_path, gt_path;
	std::vector<std::string> positional;
	for (int i = 1; i < argc; i++)
	{
		const std::string a = argv[i];
		auto value = [&]() -> std::string {
			if (i + 1 >= argc) usage();
			return argv[++i];
		};
		if (a == "--seed") seed = std::stoull(value());
		else if (a == "--alpha")
		{
			const std::string v = value();
			if (std::sscanf(v.c_str(), "%lf,%lf,%lf,%lf", &alpha[0], &alpha[1], &alpha[2], &alpha[3]) != 4)
				usage();
		}
		else if (a == "--max-scans") max_scans = std::stoull(value());
		else if (a == "--dump-odometry") dump_path = value();
		else if (a == "--ground-truth") gt_path = value();
		else if (!a.empty() && a[0] == '-') usage();
		else positional.push_back(a);
	}
	if (positional.size() != 2) usage();
	for (double a : alpha)
		if (!(std::isfinite(a) && a >= 0)) fail("--alpha", "every alpha must be finite and >= 0");

	const std::vector<Scan> scans = read_carmen(positional[0], max_scans);
	float max_range = 0;
	for (const Scan& s : scans)
		for (float r : s.ranges) max_range = std::max(max_range, r);

	// The noisy increments, exactly as carmen.rs `noisy_odometry`.
	ChaCha8 rng(seed);
	std::vector<Increment> noisy;
	for (size_t i = 1; i < scans.size(); i++)
		noisy.push_back(sample(odometry_increment(scans[i - 1].pose, scans[i].pose), alpha, rng));

	if (!dump_path.empty())
	{
		FILE* f = std::fopen(dump_path.c_str(), "w");
		if (!f) fail(dump_path, "cannot write");
		for (size_t i = 0; i < noisy.size(); i++)
		{
			uint64_t b[3];
			std::memcpy(&b[0], &noisy[i].rot1, 8);
			std::memcpy(&b[1], &noisy[i].trans, 8);
			std::memcpy(&b[2], &noisy[i].rot2, 8);
			std::fprintf(f, "%zu %.17g %.17g %.17g %llu %llu %llu\n", i, noisy[i].rot1, noisy[i].trans,
						 noisy[i].rot2, static_cast<unsigned long long>(b[0]),
						 static_cast<unsigned long long>(b[1]), static_cast<unsigned long long>(b[2]));
		}
		std::fclose(f);
	}
	if (!gt_path.empty())
	{
		FILE* f = std::fopen(gt_path.c_str(), "w");
		if (!f) fail(gt_path, "cannot write");
		std::fprintf(f, "# i t_s x_m y_m theta_rad (corrected laser pose, the reference trajectory)\n");
		for (size_t i = 0; i < scans.size(); i++)
			std::fprintf(f, "%zu %.17g %.17g %.17g %.17g\n", i, scans[i].t_s, scans[i].pose.x, scans[i].pose.y,
						 scans[i].pose.theta);
		std::fclose(f);
	}

	// The filter's motion model: MRPT's Gaussian model with coefficients that bound the
	// first-order std of the injected noise (see README.md, "Odometry").
	mrpt::obs::CActionRobotMovement2D::TMotionModelOptions motion;
	motion.modelSelection = mrpt::obs::CActionRobotMovement2D::mmGaussian;
	motion.gaussianModel.a1 = std::sqrt(alpha[2]);  // m per m driven
	motion.gaussianModel.a2 = std::sqrt(alpha[3]);  // m per rad turned
	motion.gaussianModel.a3 = std::sqrt(2.0 * alpha[1]);  // rad per m driven
	motion.gaussianModel.a4 = std::sqrt(alpha[0]);  // rad per rad turned
	motion.gaussianModel.minStdXY = 0.01;  // MRPT's defaults
	motion.gaussianModel.minStdPHI = 0.2 * kPi / 180.0;

	mrpt::io::CFileGZOutputStream file(positional[1]);
	auto out = mrpt::serialization::archiveFrom(file);
	for (size_t i = 0; i < scans.size(); i++)
	{
		const Scan& s = scans[i];
		const auto stamp = mrpt::Clock::fromDouble(s.t_s);

		mrpt::obs::CActionCollection actions;
		mrpt::obs::CActionRobotMovement2D movement;
		movement.timestamp = stamp;
		mrpt::poses::CPose2D increment(0, 0, 0);
		if (i > 0)
		{
			const Increment& u = noisy[i - 1];
			increment = mrpt::poses::CPose2D(u.trans * std::cos(u.rot1), u.trans * std::sin(u.rot1),
											 wrap_angle(u.rot1 + u.rot2));
		}
		movement.computeFromOdometry(increment, motion);
		actions.insert(movement);

		auto scan = mrpt::obs::CObservation2DRangeScan::Create();
		scan->sensorLabel = "LASER";
		scan->timestamp = stamp;
		const size_t n = s.ranges.size();
		// MRPT spreads n beams evenly over [-aperture/2, +aperture/2]; the CARMEN beams run
		// from -pi/2 to -pi/2 + (n-1) step, so aperture = (n-1) step and the sensor is yawed by
		// the offset of that span's centre (-0.5 deg for 180 beams).
		const double span = static_cast<double>(n - 1) * s.step_rad;
		scan->aperture = static_cast<float>(span);
		scan->rightToLeft = true;
		scan->maxRange = max_range;
		scan->sensorPose = mrpt::poses::CPose3D(0, 0, 0, -kPi / 2.0 + span / 2.0, 0, 0);
		scan->resizeScan(n);
		for (size_t k = 0; k < n; k++)
		{
			scan->setScanRange(k, s.ranges[k]);
			scan->setScanRangeValidity(k, s.ranges[k] < max_range - kNoReturnMarginM);
		}
		mrpt::obs::CSensoryFrame frame;
		frame.insert(scan);

		out << actions << frame;
	}
	std::cerr << "converted " << scans.size() << " scans (" << noisy.size() << " noisy increments, seed " << seed
			  << ", alpha " << alpha[0] << "," << alpha[1] << "," << alpha[2] << "," << alpha[3]
			  << ", max range " << max_range << " m) to " << positional[1] << "\n";
	return 0;
}
